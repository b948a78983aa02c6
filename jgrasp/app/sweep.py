"""Sweeps: ``make sweep SWEEP=<name>`` runs ``experiments/sweeps/<name>.py``.

A sweep file is plain Python::

    def get_sweep():
        # base experiment (a name in experiments/ or a ConfigDict) and one override dict per run
        return "quickstart", [{"seed": s, "optim.lr": lr}
                              for s, lr in itertools.product(range(4), (1e-3, 3e-4))]

Override keys are dotted config paths. Runs whose configs differ only in
*replica fields* (``seed``, ``optim.lr``, ``optim.weight_decay`` and the
``*_weight`` fields of ``config.loss``) are trained TOGETHER: one program, the
step vmapped over a leading replica axis, one compile, one pass over the data
feeding all replicas (the data stream is the one of the group's first seed;
each replica's seed drives its initialisation and its in-step randomness).
Runs that change shapes or code paths (variant, image size, module switches)
form their own groups, trained one after another.

Output under ``runs/sweeps/<sweep>/``: one folder per run (``config.json``,
final checkpoint, ``result.json``; ``load_params`` and ``make eval`` work on
it), ``group-<k>/`` with the shared logs and resumable checkpoints of each
vmapped group, and ``results.csv``: a row per run, then for every set of runs
that differ only in ``seed`` a ``mean`` and a ``std`` row.
"""

from __future__ import annotations

import copy
import csv
import importlib.util
import json
import os
from collections.abc import Sequence
from typing import Any

import jax
import ml_collections
import numpy as np

from jgrasp.app import experiment
from jgrasp.eval import run as eval_run
from jgrasp.runtime import checkpoint, compile_cache, distributed
from jgrasp.train import loop

REPLICA_FIELDS_FIXED = ("seed", "optim.lr", "optim.weight_decay")


def is_replica_field(key: str) -> bool:
    """Whether runs differing in ``key`` can be trained together by the vmapped step."""
    return key in REPLICA_FIELDS_FIXED or (key.startswith("loss.") and key.endswith("_weight")
                                           and key.count(".") == 1)


def _hparam_name(key: str) -> str:
    """Dotted config key -> the name ``loop.train(hparams=...)`` uses."""
    return {"seed": "seed", "optim.lr": "lr", "optim.weight_decay": "weight_decay"}.get(
        key, key.split(".", 1)[-1])


EXPERIMENT_DIR = "experiments"
SWEEP_DIR = os.path.join(EXPERIMENT_DIR, "sweeps")


def _load_module(path: str, kind: str):
    """The Python file at ``path`` as a module (experiments are loaded by path, not by package name)."""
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
        raise ValueError("--sweep is required: a name in experiments/sweeps/ or a path to a sweep file")
    path = name_or_path if name_or_path.endswith(".py") else os.path.join(SWEEP_DIR, f"{name_or_path}.py")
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


def run_id(overrides: dict[str, Any]) -> str:
    """A folder name for a run: ``optim.lr=0.0003,seed=2`` (sorted keys)."""
    if not overrides:
        return "base"
    parts = []
    for k in sorted(overrides):
        v = overrides[k]
        parts.append(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}")
    return ",".join(parts).replace("/", "_").replace(" ", "")


def apply_overrides(base: ml_collections.ConfigDict, overrides: dict[str, Any]) -> ml_collections.ConfigDict:
    """A copy of ``base`` with dotted-path overrides (``{"optim.lr": 3e-4}``), type-checked by ConfigDict."""
    # update_from_flattened_dict would add a misspelt leaf as a new field: refuse unknown keys first.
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


def plan(name: str, base: ml_collections.ConfigDict, overrides: Sequence[dict[str, Any]],
         root: str = "runs/sweeps") -> list[dict[str, Any]]:
    """Groups the runs: ``[{"workdir", "config", "runs": [{"id", "overrides", "config", "hparams"}]}]``.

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
            raise ValueError(f"sweep {name}: duplicate runs {sorted(i for i in ids if ids.count(i) > 1)}")
        config = apply_overrides(base, group["shape_overrides"])
        # The group's data stream, and every field not varied by a replica, is the first run's.
        first = group["runs"][0]["overrides"]
        config = apply_overrides(config, {k: v for k, v in first.items() if is_replica_field(k)})
        config.name = f"{name}/group-{k}"
        config.workdir = os.path.join(root, name, f"group-{k}")
        config.train.replicas = len(group["runs"])
        out.append({"workdir": config.workdir, "config": config, "runs": group["runs"]})
    return out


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
        checkpoint.write_run_files(cfg.workdir, cfg)
        with checkpoint.make_manager(cfg.workdir, cfg.train) as manager:
            checkpoint.save(manager, result["steps"], state_i, result["layout"])
        rows.append({**{k: float(np.asarray(v)[i]) for k, v in result["metrics"].items() if np.ndim(v) == 1},
                     **{k: float(np.asarray(v)[i]) for k, v in result["val"].items() if np.ndim(v) == 1}})
    return rows


def _evaluate(run) -> dict[str, float]:
    """Test-split metrics of a finished run (the scalars of its eval ``metrics.json``)."""
    if not run["config"].train.evaluate_at_end:
        return {}
    written = eval_run.evaluate_for_config(run["config"], ckpt=run["config"].workdir, compare=[], out=None)
    path = written.get("metrics") if isinstance(written, dict) else None
    if not path or not os.path.exists(path):
        return {}
    with open(path) as f:
        return {f"test/{k}": v for k, v in _scalars(json.load(f)).items()}


def _scalars(tree, prefix: str = "") -> dict[str, float]:
    """Numeric leaves of a nested dict/list as ``{"a/b/0": value}``."""
    out = {}
    items = tree.items() if isinstance(tree, dict) else enumerate(tree) if isinstance(tree, list) else ()
    for k, v in items:
        name = f"{prefix}{k}"
        if isinstance(v, (dict, list)):
            out.update(_scalars(v, f"{name}/"))
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            out[name] = float(v)
    return out


def summarize(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per run rows, then ``mean`` and ``std`` rows over the runs that differ only in ``seed``."""
    by_config: dict[str, list[dict[str, Any]]] = {}
    for row in rows:
        key = json.dumps({k: v for k, v in row["overrides"].items() if k != "seed"}, sort_keys=True,
                         default=str)
        by_config.setdefault(key, []).append(row)
    out = [{"row": "run", **r} for r in rows]
    for key, members in by_config.items():
        if len(members) < 2:
            continue
        metrics = sorted({k for r in members for k in r["metrics"]})
        for stat, fn in (("mean", np.mean), ("std", np.std)):
            values = {m: float(fn([r["metrics"][m] for r in members if m in r["metrics"]])) for m in metrics}
            out.append({"row": stat, "id": f"{len(members)} seeds", "overrides": json.loads(key),
                        "group": members[0]["group"], "metrics": values})
    return out


def write_csv(path: str, rows: list[dict[str, Any]]) -> None:
    metrics = sorted({k for r in rows for k in r["metrics"]})
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    tmp = f"{path}.tmp"
    with open(tmp, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["row", "id", "group", "overrides", *metrics])
        for r in rows:
            writer.writerow([r["row"], r["id"], r["group"], json.dumps(r["overrides"], sort_keys=True),
                             *[r["metrics"].get(m, "") for m in metrics]])
    os.replace(tmp, path)


def run_sweep(name_or_path: str, root: str = "runs/sweeps") -> str:
    """Runs every group of a sweep (skipping finished runs) and writes ``results.csv``; returns its path."""
    distributed.maybe_initialize_distributed()
    name, base, overrides = load_sweep(name_or_path)
    compile_cache.enable(base.train.compilation_cache_dir)
    groups = plan(name, base, overrides, root)
    print(f"sweep {name}: {len(overrides)} runs in {len(groups)} programs "
          f"({', '.join(str(len(g['runs'])) for g in groups)} replicas)")
    experiment.ensure_dataset(base)
    rows = []
    for k, group in enumerate(groups):
        runs = group["runs"]
        done = all(os.path.exists(_result_path(r)) for r in runs)
        if not done:
            for run in runs:
                experiment.ensure_dataset(run["config"])
            print(f"[{k + 1}/{len(groups)}] {group['workdir']}: {len(runs)} run(s)")
            results = _train_group(group)
            for run, metrics in zip(runs, results, strict=True):
                metrics = {**metrics, **_evaluate(run)}
                if jax.process_index() == 0:
                    with open(_result_path(run), "w") as f:
                        json.dump(metrics, f, indent=2, sort_keys=True)
        for run in runs:
            with open(_result_path(run)) as f:
                metrics = json.load(f)
            rows.append({"id": run["id"], "overrides": run["overrides"], "group": f"group-{k}",
                         "metrics": metrics})
    path = os.path.join(root, name, "results.csv")
    if jax.process_index() == 0:
        write_csv(path, summarize(rows))
        print(f"results: {path}")
    return path
