"""The ``jgrasp`` command: thin, each sub-command hands its config to one stage.

Usage (``make`` wraps these)::

    jgrasp COMMAND --config experiments/NAME.py[:VARIANT] [--config.a.b=value ...] [flags]

Commands: ``data`` (make the experiment's synthetic dataset), ``montage``
(one scene per scenario with grasps drawn), ``export-yolo`` (dataset ->
YOLO-OBB folder), ``train``, ``eval``, ``sweep``, ``model-info``, ``export`` (checkpoint ->
parity-checked ONNX), ``predict`` (checkpoint or ONNX on images -> PNGs + JSON),
``stream`` (the online layer of section 2.4 on the closed-loop cell, a bag or a folder:
task packets + logs), ``system-report`` (Tables 5-7 measured on the cell).
Overrides use ml_collections' ``--config.<field>=<value>`` syntax, e.g.
``--config.optim.lr=3e-4``.

A user error (bad input, config or run folder: :class:`jgrasp.core.errors.UserError`,
a missing file) ends in one line ``jgrasp COMMAND: error: ...`` and exit code 2;
``-v`` (or ``--verbosity=N``) shows its traceback. Other exceptions are bugs
and keep their traceback.
"""

from __future__ import annotations

import difflib
import importlib.util
import os
import sys

from absl import app, flags
from ml_collections import config_flags

COMMANDS = ("data", "montage", "export-yolo", "train", "eval", "sweep", "model-info", "export", "predict",
            "stream", "system-report")

_CONFIG = config_flags.DEFINE_config_file("config", None, "Experiment config file (experiments/NAME.py[:VARIANT]).")
_CKPT = flags.DEFINE_string("ckpt", None, "eval: checkpoint directory or step folder (default: latest of the experiment).")
_OUT = flags.DEFINE_string("out", None, "Output directory (export-yolo, eval, montage).")
_SWEEP = flags.DEFINE_string("sweep", None, "sweep: sweep file experiments/sweeps/NAME.py or NAME.")
_EXTRA = flags.DEFINE_multi_string("compare", [], "eval: more checkpoint directories to report side by side.")
_ONNX = flags.DEFINE_string("onnx", None, "predict: an exported model.onnx (instead of --ckpt).")
_INPUT = flags.DEFINE_string("input", None, "predict: an image (depth beside it), a folder, or a dataset folder.")
_SPLIT = flags.DEFINE_string("split", None, "predict: read --input as a config.data.format dataset, this split.")
_THREADS = flags.DEFINE_integer("threads", 0, "predict: ONNX Runtime intra-op threads (0 = its default).")
_SOURCE = flags.DEFINE_string("source", "synthetic", "stream: 'synthetic' (the closed-loop cell), a ROS bag, "
                              "or a folder of RGB-D frames with camera.json.")
_RATE = flags.DEFINE_float("rate", None, "stream: camera rate in Hz (0 = as fast as possible; default "
                           "config.system.stream.rate_hz).")
_FRAMES = flags.DEFINE_integer("frames", None, "stream: frames to read (0 = until the source ends; default "
                               "config.system.stream.max_frames).")


def _run(command: str) -> None:
    config = _CONFIG.value
    if command == "sweep":
        from jgrasp.app import sweep
        sweep.run_sweep(_SWEEP.value)
        return
    if config is None:
        raise app.UsageError("--config=experiments/NAME.py is required")
    if command == "data":
        from data_pipeline.synth import generate
        generate.generate_for_config(config)
    elif command == "montage":
        from data_pipeline.synth import montage
        montage.montage_for_config(config, out=_OUT.value)
    elif command == "export-yolo":
        from data_pipeline.formats import yolo_obb
        yolo_obb.export_dataset_for_config(config, out=_OUT.value)
    elif command == "train":
        from jgrasp.app import experiment
        experiment.train_and_evaluate(config)
    elif command == "eval":
        from jgrasp.eval import run
        run.evaluate_for_config(config, ckpt=_CKPT.value, compare=_EXTRA.value, out=_OUT.value)
    elif command == "model-info":
        from jgrasp.model import info
        info.print_model_info(config)
    elif command == "export":
        from jgrasp.export import onnx_export
        onnx_export.export_for_config(config, ckpt=_CKPT.value, out=_OUT.value)
    elif command == "predict":
        from jgrasp.export import predict
        predict.predict_for_config(config, input_path=_INPUT.value, ckpt=_CKPT.value, onnx_path=_ONNX.value,
                                   split=_SPLIT.value, out=_OUT.value, threads=_THREADS.value)
    elif command == "stream":
        from jgrasp.system import stream
        stream.stream_for_config(config, source=_SOURCE.value, ckpt=_CKPT.value, onnx_path=_ONNX.value,
                                 out=_OUT.value, rate_hz=_RATE.value, max_frames=_FRAMES.value,
                                 threads=_THREADS.value)
    elif command == "system-report":
        from jgrasp.system import report
        report.system_report_for_config(config, ckpt=_CKPT.value, onnx_path=_ONNX.value, out=_OUT.value)


def _fail(command: str, message: str) -> None:
    print(f"jgrasp {command}: error: {' '.join(str(message).split())}", file=sys.stderr)
    raise SystemExit(2)


def _run_reporting_input_errors(command: str) -> None:
    """Runs ``command``; errors about the user's files, config or run end with one clear line, no traceback."""
    from jgrasp.core.errors import UserError
    from jgrasp.runtime import run_log

    config = _CONFIG.value
    run_log.route(config.get("workdir") if config is not None else None,
                  verbose=flags.FLAGS["verbosity"].present)
    try:
        _run(command)
    except (UserError, FileNotFoundError) as err:
        if flags.FLAGS["verbosity"].present:
            raise
        _fail(command, str(err))


def _config_args(argv: list[str]) -> tuple[str | None, list[str]]:
    """``(--config value, [dotted fields of --config.<field> overrides])`` of a command line."""
    path, fields = None, []
    for i, arg in enumerate(argv):
        if arg.startswith("--config="):
            path = arg.split("=", 1)[1]
        elif arg == "--config" and i + 1 < len(argv):
            path = argv[i + 1]
        for prefix in ("--config.", "--noconfig."):
            if arg.startswith(prefix):
                fields.append(arg[len(prefix):].split("=", 1)[0])
    return path, fields


def _check_config_args(command: str, argv: list[str]) -> None:
    """A missing config file or an unknown ``--config.<field>`` ends in one line naming it (and the closest
    fields), instead of ml_collections' chained tracebacks; checked before anything is parsed."""
    spec, fields = _config_args(argv)
    if spec is None:
        return
    path, _, variant = spec.partition(":")
    if not os.path.isfile(path):
        folder = os.path.dirname(path) or "."
        known = sorted(os.path.splitext(f)[0] for f in os.listdir(folder) if f.endswith(".py")
                       and "def get_config" in open(os.path.join(folder, f), encoding="utf-8").read()
                       ) if os.path.isdir(folder) else []
        close = difflib.get_close_matches(os.path.splitext(os.path.basename(path))[0], known, n=3)
        _fail(command, f"{path}: no such config file"
              + (f" (did you mean {', '.join(close)}?)" if close else "")
              + (f"; experiments in {folder}/: {', '.join(known)}" if known else ""))
    if not fields:
        return
    module_spec = importlib.util.spec_from_file_location("_jgrasp_cli_config", path)
    module = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(module)
    config = module.get_config(variant) if variant else module.get_config()
    for field in fields:
        node, walked = config, "config"
        for part in field.split("."):
            keys = list(node.keys()) if hasattr(node, "keys") else []
            if part not in keys:
                close = difflib.get_close_matches(part, keys, n=3, cutoff=0.5)
                hint = (f"closest: {', '.join(f'{walked}.{k}' for k in close)}" if close
                        else f"fields of {walked}: {', '.join(sorted(map(str, keys)))}" if keys
                        else f"{walked} is a value, not a section")
                _fail(command, f"--config.{field}: {walked} has no field {part!r} ({hint})")
            node, walked = node[part], f"{walked}.{part}"


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv if argv is None else argv)
    if len(argv) < 2 or argv[1] not in COMMANDS:
        if len(argv) >= 2 and not argv[1].startswith("-"):
            close = difflib.get_close_matches(argv[1], COMMANDS, n=1)
            print(f"jgrasp: unknown command {argv[1]!r}" + (f" (did you mean {close[0]!r}?)" if close else ""),
                  file=sys.stderr)
        print(__doc__)
        raise SystemExit(2)
    command = argv.pop(1)
    # A bare -v means "show tracebacks" (absl's -v wants a level).
    argv = [a if a != "-v" or (i + 1 < len(argv) and argv[i + 1].lstrip("-").isdigit()) else "--verbosity=0"
            for i, a in enumerate(argv)]
    _check_config_args(command, argv[1:])
    app.run(lambda _: _run_reporting_input_errors(command), argv=argv)


if __name__ == "__main__":
    main()
