"""The ``jgrasp`` command: thin, each sub-command hands its config to one stage.

Usage (``make`` wraps these)::

    jgrasp COMMAND --config experiments/NAME.py[:VARIANT] [--config.a.b=value ...] [flags]

Commands: ``data`` (make the experiment's synthetic dataset), ``montage``
(one scene per scenario with grasps drawn), ``export-yolo`` (dataset ->
YOLO-OBB folder), ``train``, ``eval``, ``sweep``, ``model-info``.
Overrides use ml_collections' ``--config.<field>=<value>`` syntax, e.g.
``--config.optim.lr=3e-4``.
"""

from __future__ import annotations

import sys

from absl import app, flags
from ml_collections import config_flags

COMMANDS = ("data", "montage", "export-yolo", "train", "eval", "sweep", "model-info")

_CONFIG = config_flags.DEFINE_config_file("config", None, "Experiment config file (experiments/NAME.py[:VARIANT]).")
_CKPT = flags.DEFINE_string("ckpt", None, "eval: checkpoint directory or step folder (default: latest of the experiment).")
_OUT = flags.DEFINE_string("out", None, "Output directory (export-yolo, eval, montage).")
_SWEEP = flags.DEFINE_string("sweep", None, "sweep: sweep file experiments/sweeps/NAME.py or NAME.")
_EXTRA = flags.DEFINE_multi_string("compare", [], "eval: more checkpoint directories to report side by side.")


def _run(command: str) -> None:
    config = _CONFIG.value
    if command == "sweep":
        from jgrasp.train import sweep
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
        from jgrasp.train import loop
        loop.train_and_evaluate(config)
    elif command == "eval":
        from jgrasp.eval import run
        run.evaluate_for_config(config, ckpt=_CKPT.value, compare=_EXTRA.value, out=_OUT.value)
    elif command == "model-info":
        from jgrasp.model import info
        info.print_model_info(config)


def _run_reporting_input_errors(command: str) -> None:
    """Runs ``command``; errors about the user's files or run end with one clear line, no traceback."""
    from data_pipeline.sample import SampleError
    from jgrasp.geometry import DegenerateGraspError
    from jgrasp.train.step import NonFiniteLossError

    try:
        _run(command)
    except (FileNotFoundError, SampleError, DegenerateGraspError, NonFiniteLossError) as err:
        print(f"jgrasp {command}: error: {err}", file=sys.stderr)
        raise SystemExit(1) from None


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv if argv is None else argv)
    if len(argv) < 2 or argv[1] not in COMMANDS:
        print(__doc__)
        raise SystemExit(2)
    command = argv.pop(1)
    app.run(lambda _: _run_reporting_input_errors(command), argv=argv)


if __name__ == "__main__":
    main()
