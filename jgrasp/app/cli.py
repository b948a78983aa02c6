"""The ``jgrasp`` command: thin, each sub-command hands its config to one stage.

``jgrasp COMMAND --config=experiments/NAME.py[:VARIANT] [--config.FIELD=VALUE ...] [flags]``
(``make COMMAND EXP=NAME ARGS="..."`` wraps it). :data:`COMMANDS` is the one table of the
commands: what each does, the flags :func:`_run` hands it and an example; ``jgrasp --help``
and ``jgrasp COMMAND --help`` are printed from it (absl's own ``--help`` would list every flag
of every command; ``--helpfull`` still does). ``jgrasp config`` prints an experiment's
resolved config, each field with where its value was set. Overrides use ml_collections'
``--config.FIELD=VALUE`` syntax, e.g. ``--config.optim.lr=3e-4``, type-checked against the
experiment's values.

A user error (bad input, config or run folder: :class:`jgrasp.core.errors.UserError`,
a missing file, an unknown command) ends in one line ``jgrasp COMMAND: error: ...`` and exit
code 2; ``-v`` (or ``--verbosity=N``) shows its traceback. Other exceptions are bugs
and keep their traceback.
"""

from __future__ import annotations

import difflib
import importlib.util
import inspect
import os
import sys
import textwrap
from typing import NamedTuple

import ml_collections
from absl import app, flags
from ml_collections import config_flags

from jgrasp.core.errors import UserError
from jgrasp.runtime import huge_pages, run_log, termination

_CONFIG = config_flags.DEFINE_config_file(
    "config",
    None,
    "Experiment config file experiments/NAME.py[:VARIANT]; --config.FIELD=VALUE "
    "overrides one of its fields (jgrasp config lists them).",
)
_CKPT = flags.DEFINE_string(
    "ckpt",
    None,
    "Checkpoint folder or step folder (default: the experiment's best by "
    "config.train.best_metric, else its latest).",
)
_OUT = flags.DEFINE_string(
    "out", None, "Where the output goes (jgrasp COMMAND --help says what and the default)."
)
_SWEEP = flags.DEFINE_string("sweep", None, "Sweep file experiments/sweeps/NAME.py, or NAME.")
_TABLE_ONLY = flags.DEFINE_bool(
    "table_only",
    False,
    "Train nothing: write results.csv and results.md from the runs already finished.",
)
_EXTRA = flags.DEFINE_multi_string(
    "compare", [], "More checkpoint folders, evaluated the same way and reported beside --ckpt."
)
_ONNX = flags.DEFINE_string(
    "onnx",
    None,
    "An exported model.onnx to run with ONNX Runtime instead of a checkpoint (not with --ckpt).",
)
_INPUT = flags.DEFINE_string(
    "input",
    None,
    "An image (its depth beside it), a folder of images, or a dataset folder (with --split).",
)
_SPLIT = flags.DEFINE_string(
    "split", None, "Read --input as a config.data.format dataset and run on this split."
)
_THREADS = flags.DEFINE_integer("threads", 0, "ONNX Runtime intra-op threads (0 = its default).")
_SOURCE = flags.DEFINE_string(
    "source",
    "synthetic",
    "'synthetic' (the closed-loop cell, the default), a ROS bag, or a "
    "folder of RGB-D frames with camera.json.",
)
_RATE = flags.DEFINE_float(
    "rate",
    None,
    "Camera rate in Hz (0 = as fast as possible; default config.system.stream.rate_hz).",
)
_FRAMES = flags.DEFINE_integer(
    "frames",
    None,
    "Frames to read (0 = until the source ends; default config.system.stream.max_frames).",
)


class Command(NamedTuple):
    """One ``jgrasp`` command, as its help shows it."""

    summary: str  # one line, for ``jgrasp --help``
    about: str  # one paragraph, for ``jgrasp COMMAND --help``
    # The flags ``_run`` hands the command -> what they mean there (None: the flag's own help).
    flags: dict[str, str | None]
    example: str


COMMANDS: dict[str, Command] = {
    "data": Command(
        "make the experiment's synthetic dataset in config.data.root",
        "Generates the scenes of config.scenes into config.data.root as shards with a manifest, "
        "in config.scenes.num_workers processes, with a progress bar. It resumes: shards already "
        "written are kept, and a complete dataset made by the same config is left as it is.",
        {"config": None},
        "jgrasp data --config=experiments/quickstart.py --config.scenes.num_workers=4",
    ),
    "montage": Command(
        "one scene per scenario with its grasps drawn (a PNG)",
        "Renders the first scene of each scenario of config.scenes (with the dataset's seeds, so "
        "they are dataset scenes) with its grasp rectangles, depth and masks, as one PNG.",
        {"config": None, "out": "The PNG file or a folder (default <config.workdir>/montage.png)."},
        "jgrasp montage --config=experiments/quickstart.py --out=/tmp/montage.png",
    ),
    "export-yolo": Command(
        "the experiment's dataset as a YOLO-OBB folder",
        "Converts the native dataset at config.data.root (jgrasp data makes it) to a YOLO-OBB "
        "folder: images, labels, depth and data.yaml, for every split that has shards.",
        {
            "config": None,
            "out": "The folder, absent or empty (default <config.data.root>_yolo_obb).",
        },
        "jgrasp export-yolo --config=experiments/quickstart.py --out=/tmp/quickstart_yolo",
    ),
    "train": Command(
        "train (making the data if missing, resuming), then evaluate",
        "Makes the dataset if config.data.root has none, trains from the last checkpoint in "
        "config.workdir (from scratch if there is none), then evaluates the test split when "
        "config.train.evaluate_at_end is set, and prints where the checkpoints, logs and loss "
        "curves are. Every setting is a config field: see jgrasp config.",
        {"config": None},
        "jgrasp train --config=experiments/quickstart.py --config.optim.lr=3e-4 "
        "--config.train.steps=2000",
    ),
    "eval": Command(
        "report, metrics and pictures for a checkpoint, several side by side",
        "Evaluates a checkpoint on config.eval.split (the paper's tables, rectangle metrics and "
        "simulated grasps) and writes report.md, metrics.json and PNGs; every --compare "
        "checkpoint is evaluated the same way and reported beside it.",
        {
            "config": None,
            "ckpt": None,
            "compare": None,
            "out": "The report's folder (default <config.workdir>/eval).",
        },
        "jgrasp eval --config=experiments/quickstart.py --compare=runs/other/ckpt",
    ),
    "sweep": Command(
        "run a sweep file: its runs, their evaluation, a CSV and the ablation table",
        "Runs every override set of experiments/sweeps/NAME.py on its base experiment (runs that "
        "differ only in seed, learning rate, weight decay or loss weights train together as one "
        "vmapped program), evaluates every run on the test split and writes "
        "runs/sweeps/NAME/results.csv (a row per run with losses and test metrics, plus mean and "
        "std rows over seeds) and results.md (one row per switch, mean ± std over seeds), both "
        "rewritten after every program with the runs finished so far. Finished runs are skipped "
        "when it is started again.",
        {"sweep": None, "table_only": None},
        "jgrasp sweep --sweep=tiny_sweep",
    ),
    "model-info": Command(
        "parameter count and forward FLOPs of the experiment's model",
        "Builds config.model for config.data's input and prints its module switches, output "
        "shape, parameters per part and forward GFLOPs per image (XLA cost analysis); nothing "
        "is trained or read from disk.",
        {"config": None},
        "jgrasp model-info --config=experiments/paper.py",
    ),
    "export": Command(
        "a checkpoint as parity-checked ONNX",
        "Exports a checkpoint with jax2onnx (dynamic batch, the input contract in its metadata, "
        "the grasp prior beside it) and writes model.onnx only if ONNX Runtime matches JAX on "
        "the experiment's samples (the parity gate).",
        {
            "config": None,
            "ckpt": None,
            "out": "The export folder (default <config.workdir>/export).",
        },
        "jgrasp export --config=experiments/quickstart.py",
    ),
    "predict": Command(
        "a checkpoint or ONNX model on images: PNGs with grasps and detections.json",
        "Runs the experiment's checkpoint, or an exported ONNX model, on an image (its depth "
        "beside it), a folder of images or a dataset split, and writes one PNG per image with "
        "its grasps drawn and detections.json, in the images' own pixels.",
        {
            "config": None,
            "ckpt": None,
            "onnx": None,
            "input": None,
            "split": None,
            "threads": None,
            "out": "The output folder (default <config.workdir>/predict).",
        },
        "jgrasp predict --config=experiments/quickstart.py "
        "--onnx=runs/quickstart/export/model.onnx --input=data/quickstart --split=test",
    ),
    "stream": Command(
        "the online layer (section 2.4) on the closed-loop cell, a ROS bag or a folder",
        "Runs the experiment's predictor on a camera source through the online layer "
        "(config.system: track buffer, checks, scheduler, feedback) and logs the task packets, "
        "rejections, feedback and latencies; packets also go out over ZeroMQ when "
        "config.system.stream.zmq_pub is set.",
        {
            "config": None,
            "source": None,
            "ckpt": None,
            "onnx": None,
            "rate": None,
            "frames": None,
            "threads": None,
            "out": "The logs' folder (default <config.workdir>/stream/<source name>).",
        },
        "jgrasp stream --config=experiments/quickstart.py --frames=200 --rate=30",
    ),
    "system-report": Command(
        "Tables 5-7 and an overload run, measured on the synthetic cell",
        "Measures the online layer on the closed-loop cell: latency per backend (JAX, and ONNX "
        "Runtime when an exported model is there), the closed loop per scenario, the module "
        "ablation with Eq. 17 and an overload run; writes Markdown, JSON and PNGs.",
        {
            "config": None,
            "ckpt": "The JAX backend's checkpoint (default: the experiment's best).",
            "onnx": (
                "The ONNX backend's model (default <config.workdir>/export/model.onnx, if there)."
            ),
            "out": "The report's folder (default <config.workdir>/system_report).",
        },
        "jgrasp system-report --config=experiments/tiny.py",
    ),
    "config": Command(
        "every field of the experiment's config, its value and where it was set",
        "Loads the experiment as every command does (--config.FIELD=VALUE overrides included) "
        "and prints each field's dotted path, its value and where that was set: default (the "
        "value of experiments/base.py's base_config(name)), experiment (changed by the "
        "experiment file) or command line (a --config.FIELD flag). Nothing is built or written.",
        {"config": None},
        "jgrasp config --config=experiments/quickstart.py --config.optim.lr=3e-4",
    ),
}


def _run(command: str) -> None:
    # Each command imports only its own stage, so `jgrasp --help` or `jgrasp data` does not pay for
    # importing jax, onnxruntime or pybullet (seconds on a 2-core machine).
    config = _CONFIG.value
    if command == "sweep":
        if not _SWEEP.value:
            raise UserError(
                "--sweep=NAME is required: experiments/sweeps/NAME.py or a sweep file "
                "(jgrasp sweep --help)"
            )
        from jgrasp.app import sweep

        sweep.run_sweep(_SWEEP.value, table_only=_TABLE_ONLY.value)
        return
    if config is None:
        raise UserError(f"--config=experiments/NAME.py is required (jgrasp {command} --help)")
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
        from data_pipeline import config as data_config
        from jgrasp.model import info

        info.print_model_info(config, data_config.image_shape(config.data))
    elif command == "export":
        from jgrasp.export import onnx_export

        onnx_export.export_for_config(config, ckpt=_CKPT.value, out=_OUT.value)
    elif command == "predict":
        from jgrasp.export import predict

        predict.predict_for_config(
            config,
            input_path=_INPUT.value,
            ckpt=_CKPT.value,
            onnx_path=_ONNX.value,
            split=_SPLIT.value,
            out=_OUT.value,
            threads=_THREADS.value,
        )
    elif command == "stream":
        from jgrasp.system import stream

        stream.stream_for_config(
            config,
            source=_SOURCE.value,
            ckpt=_CKPT.value,
            onnx_path=_ONNX.value,
            out=_OUT.value,
            rate_hz=_RATE.value,
            max_frames=_FRAMES.value,
            threads=_THREADS.value,
        )
    elif command == "system-report":
        from jgrasp.system import report

        report.system_report_for_config(
            config, ckpt=_CKPT.value, onnx_path=_ONNX.value, out=_OUT.value
        )
    elif command == "config":
        # config_flags keeps what it parsed: the --config argument, and {dotted path: value} of the
        # --config.FIELD flags it applied (get_override_values), so no second parse of argv.
        config_flag = flags.FLAGS["config"]
        print_config(
            config,
            config_flags.get_config_filename(config_flag),
            config_flags.get_override_values(config_flag),
        )


def _fail(command: str, message: str) -> None:
    print(f"jgrasp {command}: error: {' '.join(str(message).split())}", file=sys.stderr)
    raise SystemExit(2)


def _run_reporting_input_errors(command: str) -> None:
    """Runs ``command``; an error about the user's files, config or run ends in one clear line.

    No traceback, unless ``-v`` asks for it.
    """
    config = _CONFIG.value
    # ``config`` only reads: it starts no run, so no run log either.
    run_log.route(
        config.get("workdir") if config is not None and command != "config" else None,
        verbose=flags.FLAGS["verbosity"].present,
    )
    try:
        _run(command)
    except (UserError, FileNotFoundError) as err:
        if flags.FLAGS["verbosity"].present:
            raise
        _fail(command, str(err))


def _load_module(path: str, name: str):
    """The Python file at ``path`` as a module, loaded by path as config_flags loads ``--config``
    (the library does not import the ``experiments`` package)."""
    module_spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(module)
    return module


def _load_experiment(spec: str) -> tuple[object, ml_collections.ConfigDict]:
    """``(module, its get_config() result)`` of ``experiments/NAME.py[:VARIANT]``."""
    path, _, variant = spec.partition(":")
    module = _load_module(path, "_jgrasp_cli_config")
    return module, module.get_config(variant) if variant else module.get_config()


def _leaves(config: ml_collections.ConfigDict, prefix: str = ""):
    """``(dotted path, value)`` of every field of ``config`` that is not a section, in its order."""
    for key, value in config.items():
        if isinstance(value, ml_collections.ConfigDict):
            yield from _leaves(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}", value


SOURCES = ("default", "experiment", "command line")


def config_sources(
    config: ml_collections.ConfigDict, spec: str, overrides
) -> tuple[list[tuple[str, object, str]], str | None]:
    """Where each field of ``config`` was set, and what ``default`` means.

    ``config``: the experiment ``spec`` (``experiments/NAME.py[:VARIANT]``) with the command-line
    ``overrides`` (``{dotted path: value}``) applied. Returns ``([(dotted path, value, source),
    ...], "base_config('NAME') (FILE)" or None)``; ``source`` is one of :data:`SOURCES`: "command
    line" for an override, "default" where the value is the one of ``base_config(name)`` (the
    function the experiment imported, else the one of ``base.py`` beside it; ``name`` is the
    experiment's own ``config.name``), else "experiment".
    """
    path = spec.partition(":")[0]
    module, experiment = _load_experiment(spec)
    base_fn = getattr(module, "base_config", None)
    beside = os.path.join(os.path.dirname(path), "base.py")
    if not callable(base_fn) and os.path.isfile(beside):
        base_fn = getattr(_load_module(beside, "_jgrasp_cli_base"), "base_config", None)
    base, described = {}, None
    if callable(base_fn):
        name = experiment.get("name", "")
        base = dict(_leaves(base_fn(name)))
        where = inspect.getsourcefile(base_fn)
        described = (
            f"base_config({name!r}) ({os.path.relpath(where) if where else base_fn.__module__})"
        )
    rows = []
    for field, value in _leaves(config):
        if any(field == key or field.startswith(f"{key}.") for key in overrides):
            source = "command line"
        elif field in base and type(base[field]) is type(value) and base[field] == value:
            source = "default"
        else:
            source = "experiment"
        rows.append((field, value, source))
    return rows, described


def print_config(config: ml_collections.ConfigDict, spec: str, overrides) -> None:
    """``jgrasp config``: every field of ``config`` (see :func:`config_sources`), a line each.

    Grouped by section (top-level fields first): dotted path, value in Python syntax, where it
    was set.
    """
    rows, base = config_sources(config, spec, overrides)
    counts = {source: sum(row[2] == source for row in rows) for source in SOURCES}
    print(f"{spec}: {len(rows)} fields ({', '.join(f'{n} {s}' for s, n in counts.items())})")
    print(
        f"  default: the value of {base}"
        if base
        else f"  default: none (no base_config in {spec.partition(':')[0]} or beside it)"
    )
    print(
        f"  experiment: set by {spec.partition(':')[0]}; command line: a --config.FIELD=VALUE flag"
    )
    lines = sorted(
        ((field, repr(value), source) for field, value, source in rows),
        key=lambda line: "." in line[0],
    )  # stable: top-level fields first, then sections
    path_width = max((len(field) for field, _, _ in lines), default=0)
    value_width = min(
        max((len(value) for _, value, _ in lines), default=0), 40
    )  # longer: shifts its line
    section = None
    for field, value, source in lines:
        head = field.split(".")[0] if "." in field else ""
        if head != section:
            print(f"\n[{head}]" if head else "")
            section = head
        print(f"{field:<{path_width}}  {value:<{value_width}}  {source}")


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
                fields.append(arg[len(prefix) :].split("=", 1)[0])
    return path, fields


def _check_config_args(command: str, argv: list[str]) -> None:
    """A missing config file or an unknown ``--config.<field>`` ends in one line naming it.

    The line names the closest fields too, instead of ml_collections' chained tracebacks;
    checked before anything is parsed.
    """
    spec, fields = _config_args(argv)
    if spec is None:
        return
    path = spec.partition(":")[0]
    if not os.path.isfile(path):
        folder = os.path.dirname(path) or "."
        known = (
            sorted(
                os.path.splitext(f)[0]
                for f in os.listdir(folder)
                if f.endswith(".py")
                and "def get_config" in open(os.path.join(folder, f), encoding="utf-8").read()
            )
            if os.path.isdir(folder)
            else []
        )
        close = difflib.get_close_matches(os.path.splitext(os.path.basename(path))[0], known, n=3)
        _fail(
            command,
            f"{path}: no such config file"
            + (f" (did you mean {', '.join(close)}?)" if close else "")
            + (f"; experiments in {folder}/: {', '.join(known)}" if known else ""),
        )
    if not fields:
        return
    _, config = _load_experiment(spec)
    for field in fields:
        node, walked = config, "config"
        for part in field.split("."):
            keys = list(node.keys()) if hasattr(node, "keys") else []
            if part not in keys:
                close = difflib.get_close_matches(part, keys, n=3, cutoff=0.5)
                hint = (
                    f"closest: {', '.join(f'{walked}.{k}' for k in close)}"
                    if close
                    else f"fields of {walked}: {', '.join(sorted(map(str, keys)))}"
                    if keys
                    else f"{walked} is a value, not a section"
                )
                _fail(command, f"--config.{field}: {walked} has no field {part!r} ({hint})")
            node, walked = node[part], f"{walked}.{part}"


# Intercepted before absl sees them: absl's --help lists every flag of every command. --helpfull
# still goes to absl, for the flags the libraries define too.
_HELP_FLAGS = ("--help", "-h", "-?", "--helpshort")
_WIDTH = 80  # help text columns


def usage() -> str:
    """``jgrasp --help``: how to call it, the commands with one line each, where to read more."""
    width = max(map(len, COMMANDS))
    return "\n".join(
        [
            "usage: jgrasp COMMAND --config=experiments/NAME.py[:VARIANT] "
            "[--config.FIELD=VALUE ...] [flags]",
            "",
            "Commands:",
            *(f"  {name:<{width}}  {command.summary}" for name, command in COMMANDS.items()),
            "",
            "jgrasp COMMAND --help (or jgrasp help COMMAND): "
            "what it does, the flags it reads, an example.",
            "Overrides: --config.FIELD=VALUE, e.g. --config.optim.lr=3e-4 "
            "(jgrasp config lists the fields).",
            "-v: the libraries' logs on the console, and the traceback of a user error.",
            'make runs the same: make train EXP=quickstart ARGS="--config.train.steps=20".',
        ]
    )


def command_help(name: str) -> str:
    """``jgrasp NAME --help``: what the command does, only the flags it reads, an example."""
    command = COMMANDS[name]
    others = [flag for flag in command.flags if flag != "config"]
    rows = []
    for flag, text in command.flags.items():
        if text is None and isinstance(flags.FLAGS[flag], flags.MultiFlag):
            # absl appends ";\n    repeat this option ..." to a multi flag's help.
            text = flags.FLAGS[flag].help.split(";\n", 1)[0] + " Give it once per value."
        text = text or flags.FLAGS[flag].help
        rows.append((f"--{flag}", text))
    rows.append(("-v", "Show the libraries' logs and the traceback of a user error."))
    width = max(len(flag) for flag, _ in rows)
    lines = [
        f"usage: jgrasp {name}"
        + (
            " --config=experiments/NAME.py[:VARIANT] [--config.FIELD=VALUE ...]"
            if "config" in command.flags
            else ""
        )
        + (" [flags]" if others else ""),
        "",
        textwrap.fill(command.about, _WIDTH),
        "",
        "Flags:",
    ]
    for flag, text in rows:
        lines += textwrap.wrap(
            text, _WIDTH, initial_indent=f"  {flag:<{width}}  ", subsequent_indent=" " * (width + 4)
        )
    return "\n".join([*lines, "", "Example:", f"  {command.example}"])


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv if argv is None else argv)
    first = argv[1] if len(argv) > 1 else None
    if first is None or first == "help" or first in _HELP_FLAGS:
        if len(argv) < 3:  # the commands; a bare ``jgrasp`` is a usage error
            print(usage())
            raise SystemExit(2 if first is None else 0)
        argv, first = [argv[0], argv[2], "--help"], argv[2]  # jgrasp help COMMAND
    if first not in COMMANDS:
        print(usage())
        sys.stdout.flush()  # the error line comes last, under the list
        if first.startswith("-"):
            problem = f"no command: it comes first (jgrasp COMMAND {first} ...)"
        else:
            close = difflib.get_close_matches(first, COMMANDS, n=1)
            problem = f"unknown command {first!r}" + (
                f" (did you mean {close[0]!r}?)" if close else ""
            )
        print(f"jgrasp: error: {problem}", file=sys.stderr)
        raise SystemExit(2)
    command = argv.pop(1)
    if any(arg in _HELP_FLAGS for arg in argv[1 : argv.index("--") if "--" in argv else None]):
        print(command_help(command))
        raise SystemExit(0)
    # A bare -v means "show tracebacks" (absl's -v wants a level).
    argv = [
        a
        if a != "-v" or (i + 1 < len(argv) and argv[i + 1].lstrip("-").isdigit())
        else "--verbosity=0"
        for i, a in enumerate(argv)
    ]
    _check_config_args(command, argv[1:])
    if command in ("train", "sweep") and (hint := huge_pages.advice()):
        print(hint, file=sys.stderr)
    termination.exit_on_sigterm()
    app.run(lambda _: _run_reporting_input_errors(command), argv=argv)


def entry() -> None:
    """The program: the ``jgrasp`` console script and ``python -m jgrasp.app.cli``.

    glibc reads its tunables when a process starts, so this first starts the process again with
    huge pages for large allocations where they are missing (once; ``jgrasp.runtime.huge_pages``),
    then runs :func:`main`.
    """
    huge_pages.restart_with_huge_pages(sys.orig_argv)
    main()


if __name__ == "__main__":
    entry()
