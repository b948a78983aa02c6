"""Range checks of an experiment config, run once at start-up before anything is built.

``check_config(config)`` raises :class:`~jgrasp.core.errors.ConfigError` naming the
first field that breaks its rule (``config.optim.lr = -0.001: must be > 0``), so
a typo fails in one line instead of training garbage or failing deep inside
JAX. Only fields the config has are checked (eval-only and test configs carry
some sections only). What needs the data (the class count against the
dataset's names) is :func:`data_pipeline.formats.sources.check_num_classes`.
"""

from __future__ import annotations

from collections.abc import Callable

from data_pipeline.config import CHANNEL_SETS, WHOLE_FRAME_GEOMETRIES
from data_pipeline.formats.sources import FORMATS
from data_pipeline.vocabulary import SCENARIOS
from jgrasp.core.errors import ConfigError
from jgrasp.model.config import VARIANTS

_STRIDE = (
    32  # the coarsest feature stride (jgrasp.core.grid): input and crop sides are multiples of it
)


def _int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _num(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _rules(config) -> list[tuple[str, Callable[[object], bool], str]]:
    """``(field path, predicate, rule)``; predicates may read other fields of ``config``."""
    image_size = config.get("data", {}).get("image_size", 0)

    def choice(*options):
        return (lambda v: v in options), f"must be one of {', '.join(map(repr, options))}"

    def at_least(lo):
        return (lambda v: _int(v) and v >= lo), f"must be an integer >= {lo}"

    def positive():
        return (lambda v: _num(v) and v > 0), "must be > 0"

    def non_negative():
        return (lambda v: _num(v) and v >= 0), "must be >= 0"

    def unit(closed_high=True):
        if closed_high:
            return (lambda v: _num(v) and 0 <= v <= 1), "must be in [0, 1]"
        return (lambda v: _num(v) and 0 <= v < 1), "must be in [0, 1)"

    rules = {
        "data.format": choice(*FORMATS),
        "data.channels": choice(*CHANNEL_SETS),
        "data.num_classes": at_least(1),
        "data.image_size": (
            (lambda v: _int(v) and v >= _STRIDE and v % _STRIDE == 0),
            f"must be a positive multiple of {_STRIDE} (the coarsest feature stride)",
        ),
        "data.train_crop": (
            (lambda v: _int(v) and (v == 0 or (v % _STRIDE == 0 and _STRIDE <= v <= image_size))),
            f"must be 0 (off) or a multiple of {_STRIDE} no larger than "
            f"config.data.image_size = {image_size}",
        ),
        "data.train_crop_fraction": unit(),
        "data.batch_size": at_least(1),
        "data.max_grasps": at_least(1),
        "data.num_workers": at_least(0),
        "data.depth_scale": positive(),
        "data.depth_clip": positive(),
        "data.nan_depth": choice("zero", "error"),
        "data.degenerate_grasps": choice("error", "skip"),
        "data.bad_sample": choice("error", "skip"),
        "data.augment.whole_frame_geometry": choice(*WHOLE_FRAME_GEOMETRIES),
        "data.missing_labels": choice("error", "empty"),
        **{f"data.scenario_repeats.{name}": at_least(1) for name in SCENARIOS},
        "data.targets.object_balance": non_negative(),
        "data.decode_cache": ((lambda v: isinstance(v, bool)), "must be True or False"),
        "data.decode_cache_dir": ((lambda v: isinstance(v, str)), 'must be a folder path or ""'),
        "model.variant": choice(*VARIANTS),
        "model.compute_dtype": choice("float32", "bfloat16"),
        "model.conv_impl": choice("xla", "onednn", "auto"),
        "model.norm_impl": choice("xla", "native", "auto"),
        "model.conv_precision": choice("float32", "bfloat16", "auto"),
        "model.angle_bins": (
            (lambda v: _int(v) and (v == 0 or v >= 6)),
            "must be 0 (off) or an integer >= 6 (the decoder averages the bins within 2 of the "
            "best one: fewer bins would span opposite directions)",
        ),
        "loss.angle_bin_sigma": positive(),
        "loss.angle_bin_weight": non_negative(),
        "optim.lr": positive(),
        "optim.end_lr_ratio": non_negative(),
        "optim.weight_decay": non_negative(),
        "optim.b1": unit(closed_high=False),
        "optim.b2": unit(closed_high=False),
        "optim.eps": positive(),
        "optim.warmup_steps": at_least(0),
        "optim.grad_clip_norm": non_negative(),
        "optim.ema_decay": (
            (lambda v: v is None or (_num(v) and 0 <= v < 1)),
            "must be None (no EMA) or in [0, 1)",
        ),
        "train.steps": at_least(0),
        "train.epochs": at_least(0),
        "train.log_every": at_least(0),
        "train.eval_every": at_least(0),
        "train.checkpoint_every": at_least(0),
        "train.keep_last": at_least(1),
        "train.val_batches": at_least(0),
        "train.num_devices": at_least(0),
        "train.best_mode": choice("min", "max"),
        "train.devices": choice("pmap", "shard_map"),
        "train.replica_data": choice("auto", "shared", "per_replica"),
        "eval.visibility_bins": (
            (
                lambda v: (
                    isinstance(v, (tuple, list))
                    and all(_num(e) and 0 <= e <= 1 for e in v)
                    and all(a < b for a, b in zip(v[:-1], v[1:], strict=True))
                )
            ),
            "must be edges increasing strictly within [0, 1], e.g. (0.5, 0.8)",
        ),
        "eval.label_count_bins": (
            (
                lambda v: (
                    isinstance(v, (tuple, list))
                    and all(_int(e) for e in v)
                    and all(a < b for a, b in zip((1, *v)[:-1], v, strict=True))
                )
            ),
            "must be integer edges increasing strictly from 2, e.g. (2, 4, 8, 16)",
        ),
    }
    return [(path, *rule) for path, rule in rules.items()]


def _lookup(config, path: str):
    node = config
    for part in path.split("."):
        if part not in node:
            return False, None
        node = node[part]
    return True, node


def check_config(config) -> None:
    """Raises ConfigError for the first field of ``config`` outside its range (module doc)."""
    for path, ok, rule in _rules(config):
        present, value = _lookup(config, path)
        if present and not ok(value):
            raise ConfigError(f"config.{path} = {value!r}: {rule}")
    present_alt, alternative_targets = _lookup(config, "loss.alternative_targets")
    if present_alt and alternative_targets:
        _, carried = _lookup(config, "data.targets.alternatives")
        _, assigner = _lookup(config, "loss.assigner")
        if not carried:
            raise ConfigError(
                "config.loss.alternative_targets = True needs the alternatives in the targets: "
                "set config.data.targets.alternatives = True"
            )
        if assigner == "tal":
            raise ConfigError(
                "config.loss.alternative_targets = True applies to the rule assigner, not "
                'config.loss.assigner = "tal"'
            )
    _, balance = _lookup(config, "data.targets.object_balance")
    _, assigner = _lookup(config, "loss.assigner")
    if balance and assigner == "tal":
        raise ConfigError(
            f"config.data.targets.object_balance = {balance!r} weighs the rule assigner's "
            'positives; config.loss.assigner = "tal" chooses its own (set it to 0)'
        )
    present_steps, steps = _lookup(config, "train.steps")
    present_epochs, epochs = _lookup(config, "train.epochs")
    if present_steps and present_epochs and steps == 0 and epochs == 0:
        raise ConfigError(
            "config.train.steps = 0 and config.train.epochs = 0: "
            "set one of them to a positive number"
        )
