"""Sweeps: ``make sweep SWEEP=<name>`` runs ``experiments/sweeps/<name>.py``.

A sweep file is plain Python::

    def get_sweep():
        # base experiment (a name in experiments/ or a ConfigDict) and one override dict per run
        return "quickstart", [{"seed": s, "optim.lr": lr}
                              for s, lr in itertools.product(range(4), (1e-3, 3e-4))]

Override keys are dotted config paths. Runs whose configs differ only in
*replica fields* (``seed``, ``optim.lr``, ``optim.weight_decay`` and the
``*_weight`` fields of ``config.loss``) are trained TOGETHER: one program, the
step vmapped over a leading replica axis, one compile. Each replica's seed drives
its initialisation, its in-step randomness and (``config.train.replica_data``,
default: when the group's seeds differ) its own data order and augmentation, the
stream its run would read alone (:func:`jgrasp.train.loop.replica_data_seeds`).
Runs that change shapes or code paths (variant, image size, module switches)
form their own groups, trained one after another.

Every run is then evaluated on ``config.eval.split`` (:mod:`jgrasp.eval.run`;
the runs of a group share one jitted predict function, so one compile), whatever
``config.train.evaluate_at_end`` says: the sweep's tables are about evaluation.

Output under ``runs/sweeps/<sweep>/``: one folder per run (``config.json``,
final checkpoint, ``eval/`` report, ``result.json``; ``load_params`` and ``make
eval`` work on it), ``group-<8 hex>/`` with the shared logs and resumable
checkpoints of each vmapped group (named by what it trains: :func:`program_folder`), and

* ``results.csv``: a row per run (train and val losses, ``train/images_per_s``,
  the evaluation columns of :data:`jgrasp.eval.headline.EVAL_COLUMNS`), then for
  every set of runs that differ only in ``seed`` a ``mean`` and a ``std`` row;
* ``results.md``: the ablation table, one row per *switch* (a set of overrides
  other than ``seed``; the base config first), mean ± std over its seeds of the
  evaluation columns.

Both are rewritten after every program with the runs finished so far (and the
switches still to run named), so a sweep of hours spread over several sittings
has its table at any time; ``--table_only`` writes them without training.
"""

from __future__ import annotations

import contextlib
import copy
import csv
import hashlib
import importlib.util
import json
import os
import re
from collections.abc import Sequence
from typing import Any

import jax
import ml_collections
import numpy as np
from jax.experimental import multihost_utils

from jgrasp.app import experiment
from jgrasp.core import files
from jgrasp.eval import headline
from jgrasp.eval import run as eval_run
from jgrasp.runtime import checkpoint, compile_cache, distributed, folder_lock
from jgrasp.train import loop

REPLICA_FIELDS_FIXED = ("seed", "optim.lr", "optim.weight_decay")


def is_replica_field(key: str) -> bool:
    """Whether runs differing in ``key`` can be trained together by the vmapped step."""
    return key in REPLICA_FIELDS_FIXED or (
        key.startswith("loss.") and key.endswith("_weight") and key.count(".") == 1
    )


def _hparam_name(key: str) -> str:
    """Dotted config key -> the name ``loop.train(hparams=...)`` uses."""
    return {"seed": "seed", "optim.lr": "lr", "optim.weight_decay": "weight_decay"}.get(
        key, key.split(".", 1)[-1]
    )


EXPERIMENT_DIR = "experiments"
SWEEP_DIR = os.path.join(EXPERIMENT_DIR, "sweeps")


def _load_module(path: str, kind: str):
    """The Python file at ``path`` as a module (experiments load by path, not by package name)."""
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path}: no such {kind} file")
    name = os.path.splitext(os.path.basename(path))[0]
    spec = importlib.util.spec_from_file_location(f"jgrasp_{kind}_{name}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def load_sweep(name_or_path: str):
    """``(sweep name, base config, [override dict, ...])`` of a sweep file or name.

    A sweep name is ``experiments/sweeps/<name>.py`` and a base experiment named by a
    string is ``experiments/<base>.py`` (or a path ending in ``.py``), both from the
    working directory, as ``--config=experiments/NAME.py`` is.
    """
    if not name_or_path:
        raise ValueError(
            "--sweep is required: a name in experiments/sweeps/ or a path to a sweep file"
        )
    path = (
        name_or_path
        if name_or_path.endswith(".py")
        else os.path.join(SWEEP_DIR, f"{name_or_path}.py")
    )
    name = os.path.splitext(os.path.basename(path))[0]
    module = _load_module(path, "sweep")
    if not hasattr(module, "get_sweep"):
        raise AttributeError(f"sweep {name_or_path}: defines no get_sweep()")
    base, overrides = module.get_sweep()
    if isinstance(base, str):
        base_path = base if base.endswith(".py") else os.path.join(EXPERIMENT_DIR, f"{base}.py")
        base = _load_module(base_path, "experiment").get_config()
    overrides = [dict(o) for o in overrides]
    if not overrides:
        raise ValueError(f"sweep {name_or_path}: get_sweep() returned no runs")
    return name, base, overrides


# The longest file name most file systems take (ext4, APFS, NTFS: 255 bytes).
MAX_FOLDER_BYTES = 255
_DIGEST_HEX = 12


def _override_parts(overrides: dict[str, Any]) -> list[tuple[str, str]]:
    """``[(key, "key=value"), ...]`` sorted by key, as folder names spell them."""
    parts = []
    for k in sorted(overrides):
        v = overrides[k]
        text = f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}"
        parts.append((k, text.replace("/", "_").replace(" ", "")))
    return parts


def _overrides_name(overrides: dict[str, Any]) -> str:
    """``optim.lr=0.0003,seed=2``: every override, sorted by key; ``base`` for none."""
    return ",".join(text for _, text in _override_parts(overrides)) or "base"


def run_id(overrides: dict[str, Any]) -> str:
    """A folder name for a run: ``optim.lr=0.0003,seed=2`` (sorted keys).

    A name past :data:`MAX_FOLDER_BYTES` (a sweep that spells out many switches) keeps its
    replica fields (seed, lr, ...), each other override that still fits whole, in key order, and
    ``+<12 hex>``, a digest of the whole name, before the replica fields:
    ``loss.a=True,model.b=True,+3f2a...,seed=0``. Ids stay distinct and the folder can be
    made; names that fit are unchanged, so the folders of earlier sweeps keep resuming.
    """
    name = _overrides_name(overrides)
    if len(name.encode()) <= MAX_FOLDER_BYTES:
        return name
    parts = _override_parts(overrides)
    replica = [text for k, text in parts if is_replica_field(k)]
    digest = "+" + hashlib.sha256(name.encode()).hexdigest()[:_DIGEST_HEX]
    budget = MAX_FOLDER_BYTES - len(",".join([digest, *replica]).encode())
    kept: list[str] = []
    for k, text in parts:
        # A long override that does not fit leaves room for shorter ones after it.
        if not is_replica_field(k) and len(",".join([*kept, text]).encode()) + 1 <= budget:
            kept.append(text)
    shortened = ",".join([*kept, digest, *replica])
    if len(shortened.encode()) > MAX_FOLDER_BYTES:
        raise ValueError(
            f"sweep run {name!r}: its replica fields alone make a folder name past "
            f"{MAX_FOLDER_BYTES} bytes"
        )
    return shortened


def apply_overrides(
    base: ml_collections.ConfigDict, overrides: dict[str, Any]
) -> ml_collections.ConfigDict:
    """A copy of ``base`` with dotted-path overrides (``{"optim.lr": 3e-4}``), type-checked."""
    # update_from_flattened_dict would add a misspelt leaf as a new field: refuse unknowns first.
    unknown = sorted(set(overrides) - set(_field_paths(base)))
    if unknown:
        raise KeyError(f"sweep overrides {unknown}: no such config field")
    config = copy.deepcopy(base)
    config.update_from_flattened_dict(dict(overrides))
    return config


def _field_paths(config: ml_collections.ConfigDict, prefix: str = ""):
    for key, value in config.items():
        if isinstance(value, ml_collections.ConfigDict):
            yield from _field_paths(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}"


def plan(
    name: str,
    base: ml_collections.ConfigDict,
    overrides: Sequence[dict[str, Any]],
    root: str = "runs/sweeps",
) -> list[dict[str, Any]]:
    """Groups the runs that train together (one vmapped program), one dict per group.

    ``[{"workdir", "config", "runs": [{"id", "overrides", "config", "hparams"}]}]``.
    Two runs share a group iff their configs are equal once the replica fields
    are reset to the base's values.
    """
    groups: dict[str, dict[str, Any]] = {}
    for o in overrides:
        rid = run_id(o)
        config = apply_overrides(base, o)
        config.name = f"{name}/{rid}"
        config.workdir = os.path.join(root, name, rid)
        shape_part = {k: v for k, v in o.items() if not is_replica_field(k)}
        key = json.dumps(shape_part, sort_keys=True, default=str)
        group = groups.setdefault(key, {"runs": [], "shape_overrides": shape_part})
        hparams = {_hparam_name(k): v for k, v in o.items() if is_replica_field(k)}
        group["runs"].append({"id": rid, "overrides": o, "config": config, "hparams": hparams})
    out = []
    for k, group in enumerate(groups.values()):
        ids = [r["id"] for r in group["runs"]]
        if len(set(ids)) != len(ids):
            raise ValueError(
                f"sweep {name}: duplicate runs {sorted(i for i in ids if ids.count(i) > 1)}"
            )
        config = apply_overrides(base, group["shape_overrides"])
        # The group's config takes the first run's replica fields (its seed: the data stream when
        # config.train.replica_data shares one); each replica's own values come from hparams.
        first = group["runs"][0]["overrides"]
        config = apply_overrides(config, {k: v for k, v in first.items() if is_replica_field(k)})
        # Named by what it trains, not by its place in the sweep file: rows added, removed or
        # reordered there never resume another program's checkpoint.
        # The whole names, not the ids: a program's folder does not depend on how they are cut.
        folder = program_folder(
            group["shape_overrides"], [_overrides_name(r["overrides"]) for r in group["runs"]]
        )
        config.name = f"{name}/{folder}"
        config.workdir = os.path.join(root, name, folder)
        config.train.replicas = len(group["runs"])
        out.append({"workdir": config.workdir, "config": config, "runs": group["runs"]})
    return out


def program_folder(shape_overrides: dict[str, Any], run_names: Sequence[str]) -> str:
    """``group-<8 hex>``: a digest of a program's own overrides and of its runs' whole override
    names (``optim.lr=0.0003,seed=2``, never cut) in replica order (replica r of its checkpoints
    is run r)."""
    key = json.dumps(
        {"overrides": shape_overrides, "runs": list(run_names)}, sort_keys=True, default=str
    )
    return f"group-{hashlib.sha256(key.encode()).hexdigest()[:8]}"


def numbered_folders(root: str, name: str, groups: Sequence[dict[str, Any]]) -> dict[int, str]:
    """``{group index: folder}``: the ``group-<k>`` folders of a sweep started before program
    folders were named by :func:`program_folder`, each matched to the planned group whose config
    its ``config.json`` is (name, workdir and the fields without effect on training aside).

    Only the group's first replica's seed and lr are in that config, so a folder trained on other
    seeds after the first would match too; the sweep files of this project did not change their
    seeds while a group was unfinished.
    """
    sweep_dir = os.path.join(root, name)
    if not os.path.isdir(sweep_dir):
        return {}

    def key(config: dict) -> str:
        fields = loop.training_fields(config)
        fields.pop("name", None)
        return json.dumps(fields, sort_keys=True)

    planned = {key(json.loads(g["config"].to_json_best_effort())): k for k, g in enumerate(groups)}
    # A digest of decimal digits alone looks like a number: the planned folders are never old ones.
    current = {os.path.basename(g["workdir"]) for g in groups}
    found: dict[int, str] = {}
    for entry in os.listdir(sweep_dir):
        folder = os.path.join(sweep_dir, entry)
        if entry in current:
            continue
        if re.fullmatch(r"group-\d+", entry) and os.path.exists(
            os.path.join(folder, checkpoint.CONFIG_FILE)
        ):
            k = planned.get(key(checkpoint.read_config(folder).to_dict()))
            if k is not None:
                if k in found:
                    print(f"{folder}: the same program as {found[k]}; left where it is")
                    continue
                found[k] = folder
    return found


def adopt_numbered_folders(root: str, name: str, groups: Sequence[dict[str, Any]]) -> None:
    """Renames each of :func:`numbered_folders` to its group's folder (its ``config.json`` first
    rewritten to the new name and workdir), so that its checkpoints resume and its logs stay with
    its rows. A folder whose group's folder exists already is left where it is."""
    for k, old in sorted(numbered_folders(root, name, groups).items()):
        group = groups[k]
        if os.path.exists(group["workdir"]):
            print(f"{old}: not moved to {group['workdir']}, which exists")
            continue
        saved = checkpoint.read_config(old).to_dict()
        saved.update(name=group["config"].name, workdir=group["workdir"])
        files.write_json(
            os.path.join(old, checkpoint.CONFIG_FILE), saved, indent=2, sort_keys=True, default=str
        )
        os.rename(old, group["workdir"])
        print(f"{old} -> {group['workdir']} (program folders are named by what they train)")


def _result_path(run) -> str:
    return os.path.join(run["config"].workdir, "result.json")


def _train_group(group) -> list[dict[str, Any]]:
    """Trains one group (vmapped if it has several runs); per run: ``{"train/...", "val/..."}``."""
    config = group["config"]
    runs = group["runs"]
    if len(runs) == 1:
        config = runs[0]["config"]
        config.train.replicas = 1
        result = loop.train(config)
        return [{**loop.flat_metrics(result["metrics"]), **loop.flat_metrics(result["val"])}]
    result = loop.train(config, hparams=[r["hparams"] for r in runs])
    rows = []
    for i, run in enumerate(runs):
        state_i = jax.tree.map(lambda x, i=i: np.asarray(x)[i], result["state"])
        cfg = run["config"]
        checkpoint.write_run_files(cfg.workdir, cfg, result["kernels"])
        with checkpoint.make_manager(cfg.workdir, cfg.train) as manager:
            # Already there when a sitting ended while the group's runs were being evaluated.
            if result["steps"] not in manager.all_steps():
                checkpoint.save(manager, result["steps"], state_i, result["layout"])
        # Scalars are the group's (train/images_per_s: images per second through each replica,
        # the group's step rate times the batch size; the program handles R times as many).
        per_replica = {
            k: float(np.asarray(v)[i])
            for part in (result["metrics"], result["val"])
            for k, v in part.items()
            if np.ndim(v) == 1
        }
        rows.append({**loop.flat_metrics(result["metrics"]), **per_replica})
    return rows


def _evaluate(run, predict_fns: dict) -> dict[str, float]:
    """The evaluation columns of a finished run; its report goes to ``<run workdir>/eval``.

    ``predict_fns``: kept across the runs of a group (same network), so they share one
    jitted predict function: one compile for the group instead of one per run.
    """
    written = eval_run.evaluate_for_config(
        run["config"], ckpt=run["config"].workdir, compare=[], out=None, predict_fns=predict_fns
    )
    with open(written["metrics"]) as f:
        return headline.eval_columns(json.load(f))


def median_images_per_s(workdir: str) -> float | None:
    """The median over a training run's logged windows of ``train/images_per_s`` (per replica),
    from ``<workdir>/metrics.jsonl``; ``None`` without one. A run's cost: robust to the odd slow
    window (a validation pass, a checkpoint, other work), unlike the last window's rate; in the
    quickstart most windows are crop steps, so it is mostly their rate."""
    path = os.path.join(workdir, "metrics.jsonl")
    if not os.path.exists(path):
        return None
    with open(path) as f:
        rates = [r["train/images_per_s"] for r in map(json.loads, f) if "train/images_per_s" in r]
    return float(np.median(rates)) if rates else None


def summarize(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per run rows, then ``mean`` and ``std`` rows over the runs that differ only in ``seed``."""
    by_config: dict[str, list[dict[str, Any]]] = {}
    for row in rows:
        key = json.dumps(
            {k: v for k, v in row["overrides"].items() if k != "seed"}, sort_keys=True, default=str
        )
        by_config.setdefault(key, []).append(row)
    out = [{"row": "run", **r} for r in rows]
    for key, members in by_config.items():
        if len(members) < 2:
            continue
        metrics = sorted({k for r in members for k in r["metrics"]})
        for stat, fn in (("mean", np.mean), ("std", np.std)):
            values = {
                m: float(fn([r["metrics"][m] for r in members if m in r["metrics"]]))
                for m in metrics
            }
            out.append(
                {
                    "row": stat,
                    "id": f"{len(members)} seeds",
                    "overrides": json.loads(key),
                    "group": members[0]["group"],
                    "metrics": values,
                }
            )
    return out


def write_csv(path: str, rows: list[dict[str, Any]]) -> None:
    metrics = sorted({k for r in rows for k in r["metrics"]})
    with files.atomic_path(path) as tmp, open(tmp, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["row", "id", "group", "overrides", *metrics])
        for r in rows:
            writer.writerow(
                [
                    r["row"],
                    r["id"],
                    r["group"],
                    json.dumps(r["overrides"], sort_keys=True),
                    *[r["metrics"].get(m, "") for m in metrics],
                ]
            )


def _config_value(config: ml_collections.ConfigDict, key: str) -> Any:
    node = config
    for part in key.split("."):
        node = node[part]
    return node


def switch_of(base: ml_collections.ConfigDict, overrides: dict[str, Any]) -> dict[str, Any]:
    """The overrides of a run other than ``seed`` that change ``base`` (``{}``: the base itself)."""

    def same(a, b):
        if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
            return list(a) == list(b)
        return a == b

    return {
        k: v for k, v in overrides.items() if k != "seed" and not same(_config_value(base, k), v)
    }


def _switch_label(switch: dict[str, Any]) -> str:
    if not switch:
        return "base"
    return ", ".join(
        f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in sorted(switch.items())
    )


def _mean_std_cell(values: list[float], digits: int) -> str:
    """``mean ± std`` (population std, as the std rows of results.csv) of the finite values;
    ``(k/n)`` when only k of the n seeds gave one; ``–`` when none did."""
    finite = [v for v in values if v is not None and np.isfinite(v)]
    if not finite:
        return "–"
    cell = f"{np.mean(finite):.{digits}f}"
    if len(finite) > 1:
        cell += f" ± {np.std(finite):.{digits}f}"
    return cell + (f" ({len(finite)}/{len(values)})" if len(finite) < len(values) else "")


def ablation_table(
    name: str,
    base: ml_collections.ConfigDict,
    rows: list[dict[str, Any]],
    pending: Sequence[dict[str, Any]] = (),
) -> str:
    """``results.md``: one row per switch (:func:`switch_of`; the base first, then in sweep
    order), mean ± std over its seeds of the evaluation columns and the val loss.

    ``pending``: the override dicts of the runs not finished yet; a paragraph above the table
    then says how many runs are finished and which switches (how many runs each) are still to run.
    """
    switches: dict[str, tuple[dict[str, Any], list[dict[str, Any]]]] = {}
    for row in rows:
        switch = switch_of(base, row["overrides"])
        key = json.dumps(switch, sort_keys=True, default=str)
        switches.setdefault(key, (switch, []))[1].append(row)
    ordered = sorted(switches.values(), key=lambda item: bool(item[0]))  # stable: base first
    split = base.eval.split
    present = {m for r in rows for m in r["metrics"]}
    columns = [
        (f"{split}/{suffix}", title, digits)
        for suffix, title, digits, _ in headline.EVAL_COLUMNS
        if f"{split}/{suffix}" in present
    ]
    if "train/images_per_s_median" in present:
        # What a module costs beside what it gives; rows train one after another, so this is a
        # measure of the machine at that time as well.
        columns.append(("train/images_per_s_median", "train images/s", 1))
    columns.append(("val/loss", "val loss", 4))
    header = ["switch", "seeds", *[title for _, title, _ in columns]]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    for switch, members in ordered:
        seeds = ", ".join(str(r["overrides"].get("seed", base.seed)) for r in members)
        cells = [
            _mean_std_cell([r["metrics"].get(m) for r in members], digits)
            for m, _, digits in columns
        ]
        lines.append("| " + " | ".join([_switch_label(switch), seeds, *cells]) + " |")
    sim = f"{split}/sim_success_top1" in present
    partial = []
    if pending:
        waiting: dict[str, tuple[dict[str, Any], int]] = {}
        for overrides in pending:
            switch = switch_of(base, overrides)
            key = json.dumps(switch, sort_keys=True, default=str)
            waiting[key] = (switch, waiting.get(key, (switch, 0))[1] + 1)
        partial = [
            f"**Partial: {len(rows)} of {len(rows) + len(pending)} runs finished.** Not run yet: "
            + "; ".join(
                f"{_switch_label(sw)} ({n} run{'s' * (n > 1)})" for sw, n in waiting.values()
            )
            + ". Started again, the sweep trains them (finished runs are skipped).",
            "",
        ]
    notes = [
        f"# Sweep `{name}`: ablation table",
        "",
        f"Base experiment `{base.name}`; each row changes the base by the overrides it names "
        "and is the mean ± std over its seeds (population std, as in `results.csv`) of the "
        f"`{split}` split's evaluation (`jgrasp.eval`; each run's full report is in "
        "`<run>/eval/report.md`).",
        "",
        *partial,
        *lines,
        "",
        f"mAP@0.5, mAP@0.5:0.95: rotated-IoU mAP, `config.eval.match` = `{base.eval.match}` "
        "matching. "
        f"Rectangle top-1: share of images whose best-scored detection is within "
        f"{base.eval.rect_angle_deg:g}° and IoU > {base.eval.rect_iou:g} of a labelled grasp. "
        "IoU of matched, angle error: means over detections "
        f"assigned to a ground truth with IoU ≥ {base.eval.error_match_iou:g}"
        + (
            f". Sim. success top-1: share of {split} scenes whose best-scored grasp succeeds "
            "with the simulated gripper"
            if sim
            else "; no simulated trials (the data have no scene_spec or pybullet is missing)"
        )
        + (
            ". Train images/s: images per second through each replica (the group's step rate "
            "times the batch size), the median over the run's logged windows of "
            "`train.log_every` steps (`metrics.jsonl`); rows train one after another, so other "
            "work on the machine shows in it"
            if "train/images_per_s_median" in present
            else ""
        )
        + ". `(k/n)`: only k of the n seeds gave a value (no matched detection); `–`: none did.",
        "",
    ]
    return "\n".join(notes)


def run_sweep(name_or_path: str, root: str = "runs/sweeps", table_only: bool = False) -> str:
    """Trains every group of a sweep that has a run without ``result.json``, evaluates those runs
    and writes ``results.csv`` and ``results.md``; returns the CSV's path.

    The two files are written at the start and after every group, with the finished runs so far
    (a sweep of hours, run over several sittings, has its table at any time). ``table_only``:
    train, evaluate and move nothing, only write them from the runs already finished.
    """
    distributed.maybe_initialize_distributed()
    name, base, overrides = load_sweep(name_or_path)
    compile_cache.enable(base.train.compilation_cache_dir)
    groups = plan(name, base, overrides, root)
    # One sitting per sweep folder; it owns the groups' run folders too. ``table_only`` moves
    # nothing and writes both tables atomically, so it may run beside a sitting.
    with contextlib.ExitStack() as owner:
        if not table_only:
            owner.enter_context(
                folder_lock.hold(
                    os.path.join(root, name),
                    f"running sweep {name}",
                    "wait for it to end or stop it (a later start goes on from its finished runs)",
                    process_index=jax.process_index(),
                )
            )
        print(
            f"sweep {name}: {len(overrides)} runs in {len(groups)} programs "
            f"({', '.join(str(len(g['runs'])) for g in groups)} replicas)"
        )
        path = os.path.join(root, name, "results.csv")
        table = os.path.join(root, name, "results.md")
        if table_only:
            logs = numbered_folders(root, name, groups)  # read where they are: nothing moves
        else:
            if jax.process_index() == 0:
                adopt_numbered_folders(root, name, groups)
            if jax.process_count() > 1:
                multihost_utils.sync_global_devices(f"sweep {name}: folders adopted")
            logs = {}

        def write_tables():
            if jax.process_index() != 0:
                return
            rows, pending = [], []
            for k, group in enumerate(groups):
                rows.extend(_finished_rows(group, logs.get(k, group["workdir"])))
                pending.extend(r["overrides"] for r in group["runs"] if not _finished(r))
            write_csv(path, summarize(rows))
            files.write_text(table, ablation_table(name, base, rows, pending))

        write_tables()
        for k, group in enumerate(groups):
            runs = group["runs"]
            if table_only or all(_finished(r) for r in runs):
                continue
            for run in runs:
                experiment.ensure_dataset(run["config"])
            print(f"[{k + 1}/{len(groups)}] {group['workdir']}: {len(runs)} run(s)")
            results = _train_group(group)
            predict_fns: dict = {}  # one jitted predict per network: one compile per group
            # Host 0 evaluates and writes (as make train does); the others wait for its files.
            if jax.process_index() == 0:
                for run, metrics in zip(runs, results, strict=True):
                    if _finished(run):
                        continue  # evaluated in an earlier sitting that ended inside this group
                    files.write_json(
                        _result_path(run),
                        {**metrics, **_evaluate(run, predict_fns)},
                        indent=2,
                        sort_keys=True,
                    )
            if jax.process_count() > 1:
                multihost_utils.sync_global_devices(f"sweep {name}: group-{k} evaluated")
            write_tables()
        if jax.process_index() == 0:
            print(f"results: {path}\nablation table: {table}")
        return path


def _finished(run) -> bool:
    return os.path.exists(_result_path(run))


def _finished_rows(group, log_dir: str) -> list[dict[str, Any]]:
    """Rows of the group's runs that have a ``result.json``, with the program's median images/s
    from the training log in ``log_dir`` (the group's folder)."""
    runs = group["runs"]
    # One log per program: a vmapped group's replicas share its step rate.
    rate = median_images_per_s(runs[0]["config"].workdir if len(runs) == 1 else log_dir)
    rows = []
    for run in filter(_finished, runs):
        with open(_result_path(run)) as f:
            metrics = json.load(f)
        if rate is not None:
            metrics["train/images_per_s_median"] = rate
        rows.append(
            {
                "id": run["id"],
                "overrides": run["overrides"],
                "group": os.path.basename(group["workdir"]),
                "metrics": metrics,
            }
        )
    return rows
