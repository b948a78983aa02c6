"""The training loop: :func:`train` trains one experiment config in ``config.workdir``.

One run, in order: build model/optimizer/state, resume from the last checkpoint
of ``config.workdir`` if there is one, train (tqdm bar, metrics to
``metrics.jsonl`` and TensorBoard, periodic validation loss, orbax checkpoints).
Making the dataset first and evaluating afterwards is the orchestration layer's
job (:mod:`jgrasp.app.experiment`, ``make train EXP=<name>``).

The same loop trains R replicas of a sweep together (:func:`train`,
``hparams=[...]``): one compile, the step vmapped over a leading replica axis,
each replica on the data stream of its own seed or all on one shared stream
(:func:`replica_data_seeds`, ``config.train.replica_data``).

The caller owns ``config.workdir``: ``make train`` and sweeps lock their folders
(:mod:`jgrasp.runtime.folder_lock`) so that no two trainings write one folder.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import logging
import math
import os
import sys
import time
from typing import Any

import jax
import jax.numpy as jnp
import matplotlib
import ml_collections
import numpy as np
import tqdm
from jax.experimental import multihost_utils
from tensorboardX import SummaryWriter

from data_pipeline import config as data_config
from data_pipeline import pipeline
from data_pipeline.formats import sources
from jgrasp.core import files, names
from jgrasp.core.errors import ConfigError, UserError
from jgrasp.model import detector
from jgrasp.runtime import checkpoint, config_check
from jgrasp.train import compiler_options, losses
from jgrasp.train import state as state_lib
from jgrasp.train import step as step_lib
from jgrasp.train.layout import ParamLayout

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after the headless backend is chosen)

log = logging.getLogger(__name__)

# Longest run name the progress bar shows whole: a sweep's run names spell out every override, and
# tqdm cuts a line wider than the console from the right, so the rate and the ETA would go first.
BAR_LABEL_CHARS = 48


def num_train_steps(config) -> int:
    """``train.steps``, or ``train.epochs`` × (train samples on this host // batch size)."""
    if config.train.steps > 0:
        return int(config.train.steps)
    if config.train.epochs <= 0:
        raise ValueError("set config.train.steps or config.train.epochs to a positive number")
    n = len(sources.make_source(config.data, "train")) // jax.process_count()
    per_epoch = n // int(config.data.batch_size)
    if per_epoch == 0:
        raise ConfigError(
            f"{config.data.root}: {n} train samples per host, fewer than one batch "
            f"of {config.data.batch_size}"
        )
    return int(config.train.epochs) * per_epoch


def crop_batches(config, total_steps: int) -> int | None:
    """Steps that train on ``config.data.train_crop`` crops, at the start of the run.

    The first ``config.data.train_crop_fraction`` of ``total_steps``. ``None`` when cropping
    is off (the pipeline's "every batch", moot without a crop).
    """
    if not int(config.data.train_crop):
        return None
    fraction = float(config.data.train_crop_fraction)
    if not 0.0 <= fraction <= 1.0:
        raise ValueError(f"config.data.train_crop_fraction = {fraction}: must be in [0, 1]")
    return int(round(fraction * total_steps))


# --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class TrainProgram:
    """One training program, built from a config: the model, its optimizer and step count,
    the device wrapper (:class:`~jgrasp.train.step.Parallel`), the loss forward, the flat
    parameter layout, and the replica count of a vmapped sweep. Its methods make the keys,
    the initial state and the compiled train/eval steps for that program.
    """

    config: ml_collections.ConfigDict
    model: Any
    optimizer: Any
    total_steps: int
    parallel: step_lib.Parallel
    forward: Any
    layout: ParamLayout  # where each parameter lives in the flat training state
    replicas: int  # 0 = a plain run (no replica axis)

    @classmethod
    def create(cls, config, replicas: int = 0, replica_batch: bool = False) -> TrainProgram:
        """``replica_batch``: each replica gets its own batch (a leading replica axis on the
        batch, :func:`replica_data_seeds`); else one batch feeds every replica."""
        model = detector.build_model(config.model, config.data.num_classes)
        total = num_train_steps(config)
        optimizer = state_lib.make_optimizer(config.optim, total)
        mode = config.train.devices
        devices = jax.local_devices() if mode == "pmap" else jax.devices()
        if config.train.num_devices:
            devices = devices[: int(config.train.num_devices)]
        parallel = step_lib.Parallel(
            mode,
            tuple(devices),
            replicas=max(replicas, 1),
            compiler_options=compiler_options.of_config(config.train),
            replica_batch=replica_batch,
        )
        layout = ParamLayout.of_model(model, data_config.image_shape(config.data))
        forward = step_lib.make_loss_fn(model, losses.total_loss, config.loss, layout)
        return cls(config, model, optimizer, total, parallel, forward, layout, replicas)

    def keys(self, seeds: np.ndarray):
        """``(init_key, train_key)`` from each root seed (stacked when there are replicas)."""

        def split(seed):
            init_key, train_key = jax.random.split(jax.random.key(seed))
            return init_key, train_key

        if self.replicas:
            return jax.vmap(split)(jnp.asarray(seeds, jnp.uint32))
        return split(int(seeds))

    def init_state(self, init_key, hparams: dict[str, np.ndarray] | None):
        """Host numpy state (stacked over replicas when there are some)."""

        def init(key, hp):
            return state_lib.create_train_state(
                self.model,
                self.optimizer,
                key,
                data_config.image_shape(self.config.data),
                self.config.loss,
                ema=self.config.optim.ema_decay is not None,
                hparams=hp,
            )

        fn = jax.vmap(init) if self.replicas else init
        return jax.device_get(jax.jit(fn)(init_key, hparams or {}))

    def train_step(self):
        lr_shape = state_lib.lr_shape(self.config.optim, self.total_steps)
        fn = step_lib.make_train_step(
            self.forward,
            self.optimizer,
            ema_decay=self.config.optim.ema_decay,
            lr_shape=lr_shape,
            reduce=self.parallel.reduce,
        )
        return self.parallel.wrap(fn)

    def eval_step(self):
        fn = step_lib.make_eval_step(self.forward)
        if self.replicas:
            fn = jax.vmap(fn, in_axes=(0, 0, None))
        return jax.jit(fn, compiler_options=self.parallel.compiler_options)


def validation_loss(
    program: TrainProgram, eval_fn, host_state, max_batches: int = 0
) -> dict[str, np.ndarray]:
    """Mean validation loss terms over the val split (per replica when vmapped).

    Padding rows of the last batch (``batch["valid"] == False``) are dropped first;
    the per-batch means are weighted by the number of real images.
    """
    config = program.config
    params = host_state.ema_params if host_state.ema_params is not None else host_state.params
    params = jax.device_put(params)
    weights = jax.device_put(host_state.loss_weights)
    if int(config.data.num_workers) != int(config.train.val_num_workers):
        config = copy.deepcopy(config)
        config.data.num_workers = int(config.train.val_num_workers)
    iterator = pipeline.make_iterator(
        config,
        "val",
        train=False,
        process_index=jax.process_index(),
        process_count=jax.process_count(),
    )
    sums, count = None, 0
    for i, batch in enumerate(iterator):
        if max_batches and i >= max_batches:
            break
        valid = np.asarray(batch.get("valid", np.ones(len(batch["image"]), bool)))
        if not valid.any():
            continue
        batch = {
            k: jax.tree.map(lambda x, valid=valid: x[valid], batch[k]) for k in step_lib.TRAIN_KEYS
        }
        out = jax.device_get(eval_fn(params, weights, batch))
        n = int(valid.sum())
        sums = (
            {k: n * np.asarray(v) for k, v in out.items()}
            if sums is None
            else {k: sums[k] + n * np.asarray(v) for k, v in out.items()}
        )
        count += n
    if hasattr(iterator, "close"):
        iterator.close()
    if sums is None:
        raise UserError(
            f"{config.data.root}: the val split gave no images (config.train.eval_every needs one)"
        )
    if jax.process_count() > 1:
        gathered = multihost_utils.process_allgather({"sums": sums, "count": np.asarray(count)})
        sums = {k: v.sum(axis=0) for k, v in gathered["sums"].items()}
        count = int(gathered["count"].sum())
    return {f"val/{k}": v / count for k, v in sums.items()}


class _Logger:
    """metrics.jsonl + TensorBoard events, host 0 only; replicas logged as ``replica_k/...``."""

    def __init__(self, workdir: str, enabled: bool):
        self.enabled = enabled
        self.path = os.path.join(workdir, "metrics.jsonl")
        self.writer = None
        if enabled:
            self.writer = SummaryWriter(os.path.join(workdir, "tb"))

    def drop_after(self, step: int) -> None:
        """Forgets records past ``step`` (a resumed run redoes those steps): rewrites metrics.jsonl
        atomically. TensorBoard keeps both copies of such steps; it shows the later one."""
        if not self.enabled or not os.path.exists(self.path):
            return
        with open(self.path) as f:
            lines = [line for line in f if line.strip() and json.loads(line)["step"] <= step]
        files.write_text(self.path, "".join(lines))

    def last_logged(self) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """The last logged train window and val pass (``{}`` where none): what a run resumed at its
        last step returns, since it trains nothing."""
        train, val = {}, {}
        if self.enabled and os.path.exists(self.path):
            with open(self.path) as f:
                for record in map(json.loads, filter(str.strip, f)):
                    values = {k: np.asarray(v) for k, v in record.items() if k != "step"}
                    if "train/loss" in record:
                        train = values
                    if "val/loss" in record:
                        val = values
        return train, val

    def write(self, step: int, metrics: dict[str, np.ndarray]) -> None:
        if not self.enabled:
            return
        record = {"step": step, **{k: np.asarray(v).tolist() for k, v in metrics.items()}}
        with open(self.path, "a") as f:
            f.write(json.dumps(record) + "\n")
        for k, v in metrics.items():
            v = np.asarray(v)
            if v.ndim == 0:
                self.writer.add_scalar(k, float(v), step)
            else:
                for r, x in enumerate(v.reshape(-1)):
                    self.writer.add_scalar(f"replica_{r}/{k}", float(x), step)
        self.writer.flush()

    def close(self):
        if self.writer is not None:
            self.writer.close()


def _due(step: int, every: int, last: int) -> bool:
    return step == last or (every > 0 and step % every == 0)


def train(config, *, hparams: list[dict[str, float]] | None = None) -> dict[str, Any]:
    """Trains ``config`` (one run, or R replicas differing in ``hparams``) in ``config.workdir``.

    Args:
      config: the experiment config.
      hparams: ``None`` for a plain run; else one dict per replica with keys
        ``seed``, ``lr``, ``weight_decay`` or ``*_weight`` fields of ``config.loss``
        (missing keys take the config's value). Their data: :func:`replica_data_seeds`
        (``config.train.replica_data``).

    Returns ``{"state": host TrainState (stacked over replicas, flat parameters),
    "metrics": last train metrics, "val": last validation metrics, "steps": total
    steps, "layout": the ParamLayout (``layout.unravel(state.params)`` is the tree),
    "kernels": the model's resolved Kernels}``.
    """
    # Everything that can be checked without building anything, before the work starts.
    config_check.check_config(config)
    sources.check_num_classes(config.data)
    checkpoint.check_workdir(config.workdir, config)
    replicas = len(hparams) if hparams is not None else 0
    data_seeds = replica_data_seeds(config, hparams)
    program = TrainProgram.create(config, replicas, replica_batch=data_seeds is not None)
    workdir = config.workdir
    host0 = jax.process_index() == 0
    train_cfg = config.train

    if replicas:
        seeds = np.asarray([h.get("seed", config.seed) for h in hparams])
        stacked = {
            k: np.asarray([h.get(k, _default_hparam(config, k)) for h in hparams], np.float32)
            for k in sorted({k for h in hparams for k in h} - {"seed"})
        }
        init_key, train_key = program.keys(seeds)
    else:
        stacked = None
        init_key, train_key = program.keys(config.seed)
    host_state = program.init_state(init_key, stacked)

    # Crop steps and whole-frame steps are two shapes: two compiles (the second at the switch).
    train_iter = pipeline.make_iterator(
        config,
        "train",
        train=True,
        process_index=jax.process_index(),
        process_count=jax.process_count(),
        crop_batches=crop_batches(config, program.total_steps),
        replica_seeds=data_seeds,
    )
    manager = checkpoint.make_manager(workdir, train_cfg)
    latest = manager.latest_step()
    if latest is not None and latest > program.total_steps:
        manager.close()
        if hasattr(train_iter, "close"):
            train_iter.close()
        raise ConfigError(
            f"{workdir}: already trained to step {latest}, past this config's "
            f"{program.total_steps} steps (config.train.steps): raise config.train.steps "
            "to go on, or set another config.workdir"
        )
    restored = checkpoint.restore_latest(manager, host_state, program.layout, train_iter)
    if restored is not None:
        host_state, start = restored
        _check_same_run(workdir, config)
        if start == program.total_steps:
            print(
                f"{workdir}: already trained to step {start} (config.train.steps); nothing to train"
            )
        else:
            print(f"resuming {workdir} from step {start}")
    else:
        start = 0
        checkpoint.write_run_files(workdir, config, program.model.kernels)

    train_step = program.train_step()
    eval_step = program.eval_step()
    parallel = program.parallel
    device_state = parallel.put_state(host_state)
    logger = _Logger(workdir, host0)
    logger.drop_after(start)
    total = program.total_steps
    global_batch = int(config.data.batch_size) * jax.process_count()
    bar = tqdm.tqdm(
        total=total,
        initial=start,
        desc=names.cut_middle(config.name, BAR_LABEL_CHARS),
        unit="step",
        dynamic_ncols=True,
        disable=not (train_cfg.progress_bar and host0),
    )
    acc, train_metrics, val_metrics = None, {}, {}
    if start >= total:
        train_metrics, val_metrics = logger.last_logged()
    t_window, steps_window = time.perf_counter(), 0
    try:
        positives = 0
        for step in range(start + 1, total + 1):
            batch = next(train_iter)
            if step - start <= _POSITIVES_WITHIN:
                positives += int(np.count_nonzero(np.asarray(batch["targets"]["weight"])))
                saving = _due(step, train_cfg.eval_every, total) or _due(
                    step, train_cfg.checkpoint_every, total
                )
                if not positives and (
                    step - start == min(_POSITIVES_WITHIN, total - start) or saving
                ):
                    raise UserError(
                        f"training stopped: the first {step - start} batches "
                        f"from {config.data.root} have no positive targets "
                        "(no labelled grasp lands in the image), so nothing would be learnt. "
                        "Check the labels, e.g. with python -m data_pipeline.formats.preview "
                        "(YOLO-OBB corners in pixels instead of normalised to [0, 1]? "
                        "grasps outside the image?)"
                    )
            device_state, metrics = train_step(device_state, parallel.put_batch(batch), train_key)
            metrics = parallel.unreplicate(metrics)
            acc = step_lib.accumulate(acc or step_lib.init_accumulator(metrics), metrics, step)
            steps_window += 1
            log_now = _due(step, train_cfg.log_every, total)
            eval_now = _due(step, train_cfg.eval_every, total)
            ckpt_now = eval_now or _due(step, train_cfg.checkpoint_every, total)
            if log_now or ckpt_now:
                # Copies (sum, count) to the host; raises on NaN/inf before anything is saved.
                train_metrics = {f"train/{k}": v for k, v in step_lib.summarize(acc).items()}
                acc = None
                elapsed = time.perf_counter() - t_window
                train_metrics["train/images_per_s"] = np.asarray(
                    steps_window * global_batch / elapsed
                )
                t_window, steps_window = time.perf_counter(), 0
                logger.write(step, train_metrics)
                bar.set_postfix(
                    loss=format_loss(train_metrics["train/loss"]),
                    img_s=f"{float(train_metrics['train/images_per_s']):.1f}",
                )
            if ckpt_now:
                host_state = parallel.get_state(device_state)
                if eval_now:
                    val_metrics = validation_loss(
                        program, eval_step, host_state, train_cfg.val_batches
                    )
                    logger.write(step, val_metrics)
                best = (
                    {
                        k: float(np.min(v) if train_cfg.best_mode == "min" else np.max(v))
                        for k, v in val_metrics.items()
                    }
                    if eval_now
                    else None
                )
                checkpoint.save(manager, step, host_state, program.layout, train_iter, best)
                if eval_now and host0:
                    step_dir = os.path.join(workdir, checkpoint.CKPT_DIR, str(step))
                    val_loss = format_loss(val_metrics["val/loss"])
                    bar.write(f"step {step}: val loss {val_loss}, checkpoint {step_dir}")
            bar.update(1)
    finally:
        bar.close()
        logger.close()
        manager.wait_until_finished()
        manager.close()
        if hasattr(train_iter, "close"):
            train_iter.close()
    if start >= total:
        host_state = parallel.get_state(device_state)
    return {
        "state": host_state,
        "metrics": train_metrics,
        "val": val_metrics,
        "steps": total,
        "layout": program.layout,
        "kernels": program.model.kernels,
    }


# A run stops if none of its first batches has a positive target (checked before any checkpoint is
# saved): labels that never land in the image (pixel coordinates read as normalised ones) otherwise
# train to a low, meaningless loss.
_POSITIVES_WITHIN = 4


REPLICA_DATA = ("auto", "shared", "per_replica")


def replica_data_seeds(config, hparams: list[dict[str, float]] | None) -> list[int] | None:
    """The seed of each replica's data stream, or ``None`` for one stream shared by all.

    ``config.train.replica_data``: ``"per_replica"``: replica r reads the shuffle order and
    augmentation of its own seed, the stream its run would read alone (the pipeline stacks the
    R streams, batches ``[R, B, ...]``); ``"shared"``: every replica reads ``config.seed``'s
    stream (R times less input work: differences between replicas then come from their
    initialisation, in-step randomness and hyper-parameters only); ``"auto"`` (default):
    per_replica when the replicas' seeds differ, else shared (equal seeds would read R equal
    streams).
    """
    mode = config.train.get("replica_data", "auto")
    if mode not in REPLICA_DATA:
        raise ConfigError(
            f"config.train.replica_data = {mode!r}: must be one of "
            f"{', '.join(map(repr, REPLICA_DATA))}"
        )
    if hparams is None or len(hparams) < 2 or mode == "shared":
        return None
    seeds = [int(h.get("seed", config.seed)) for h in hparams]
    if mode == "auto" and len(set(seeds)) == 1:
        return None
    return seeds


def _default_hparam(config, name: str) -> float:
    if name == "lr":
        return float(config.optim.lr)
    if name == "weight_decay":
        return float(config.optim.weight_decay)
    return float(config.loss[name])


def format_loss(value) -> str:
    v = np.asarray(value)
    return (
        f"{float(v):.4f}" if v.ndim == 0 else "[" + ", ".join(f"{x:.3f}" for x in v.ravel()) + "]"
    )


# Fields that do not change what is trained (where the run lives, how fast data arrive, the bar).
_NO_EFFECT = frozenset(
    {
        "workdir",
        "train.progress_bar",
        "train.evaluate_at_end",
        "train.compilation_cache_dir",
        "data.num_workers",
        "train.val_num_workers",
        "data.worker_buffer_size",
        "data.prefetch_buffer_size",
        "data.num_threads",
        "data.decode_cache",  # bit-identical batches either way
        "data.decode_cache_dir",
    }
)


def _check_same_run(workdir: str, config) -> None:
    """Warns when a resumed run's config differs from the one it was started with."""
    try:
        saved = checkpoint.read_config(workdir).to_dict()
    except FileNotFoundError:
        return
    before = training_fields(saved)
    after = training_fields(json.loads(config.to_json_best_effort()))
    diffs = [
        f"{k} {before.get(k, '(none)')} -> {after.get(k, '(none)')}"
        for k in sorted(set(before) | set(after))
        if before.get(k) != after.get(k)
    ]
    if diffs and jax.process_index() == 0:
        print(
            f"warning: resuming {workdir} with a config that differs from its config.json in: "
            f"{'; '.join(diffs)}",
            file=sys.stderr,
        )


def training_fields(config: dict[str, Any]) -> dict[str, str]:
    """``{dotted path: JSON value}`` of a config's fields (as a dict, e.g. a run's config.json)
    that change what is trained: all but the run's folder, its input workers and its bar."""
    return {k: v for k, v in _flat(config).items() if k not in _NO_EFFECT}


def _flat(d, prefix=""):
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = json.dumps(v, sort_keys=True, default=str)
    return out


def plot_curves(workdir: str) -> str | None:
    """``<workdir>/curves.png``: train and val loss against step, from metrics.jsonl."""
    path = os.path.join(workdir, "metrics.jsonl")
    if not os.path.exists(path):
        return None
    series: dict[str, list[tuple[int, float]]] = {}
    with open(path) as f:
        for line in f:
            record = json.loads(line)
            for key in ("train/loss", "val/loss"):
                if key in record:
                    series.setdefault(key, []).append((record["step"], np.mean(record[key])))
    fig, ax = plt.subplots(figsize=(6, 4))
    for key, points in series.items():
        steps, values = zip(*points, strict=True)
        ax.plot(steps, values, label=key, marker="o" if key.startswith("val") else None)
    ax.set_xlabel("step")
    ax.set_ylabel("loss (Eq. 9)")
    ax.set_yscale("log")
    ax.legend()
    ax.grid(alpha=0.3)
    out = os.path.join(workdir, "curves.png")
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def flat_metrics(metrics: dict[str, Any]) -> dict[str, float]:
    """Scalar metrics -> floats (for CSV rows)."""
    return {
        k: float(np.asarray(v))
        for k, v in metrics.items()
        if np.ndim(v) == 0 and math.isfinite(float(np.asarray(v)))
    }
