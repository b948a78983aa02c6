"""Range checks of a config at start-up: the field, its value and the rule, in one line."""

import pytest

from experiments import paper, quickstart, tiny
from jgrasp.core.errors import ConfigError
from jgrasp.runtime.config_check import check_config


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("optim.lr", -1e-3, "config.optim.lr = -0.001: must be > 0"),
        ("train.steps", -5, "config.train.steps = -5: must be an integer >= 0"),
        ("data.batch_size", 0, "config.data.batch_size = 0: must be an integer >= 1"),
        ("data.image_size", 100, "config.data.image_size = 100: must be a positive multiple of 32"),
        (
            "data.train_crop",
            100,
            "config.data.train_crop = 100: must be 0 \\(off\\) or a multiple of 32 no larger than "
            "config.data.image_size = 64",
        ),
        (
            "data.train_crop",
            96,
            "config.data.train_crop = 96: must be 0 \\(off\\) or a multiple of 32 no larger",
        ),
        (
            "data.channels",
            "rgbdx",
            "config.data.channels = 'rgbdx': must be one of 'rgb', 'rgbd', 'full'",
        ),
        ("train.keep_last", 0, "config.train.keep_last = 0: must be an integer >= 1"),
        (
            "data.scenario_repeats.mixed_stacking",
            0,
            "config.data.scenario_repeats.mixed_stacking = 0: must be an integer >= 1",
        ),
        (
            "model.angle_bins",
            4,
            r"config.model.angle_bins = 4: must be 0 \(off\) or an integer >= 6",
        ),
        ("loss.angle_bin_sigma", 0.0, "config.loss.angle_bin_sigma = 0.0: must be > 0"),
        ("data.decode_cache", 1, "config.data.decode_cache = 1: must be True or False"),
        ("data.decode_cache_dir", None, "config.data.decode_cache_dir = None: must be a folder"),
        ("optim.b2", 1.0, r"config.optim.b2 = 1.0: must be in \[0, 1\)"),
        (
            "data.augment.whole_frame_geometry",
            "none",
            "config.data.augment.whole_frame_geometry = 'none': must be one of 'full', 'flips'",
        ),
        (
            "optim.ema_decay",
            1.5,
            r"config.optim.ema_decay = 1.5: must be None \(no EMA\) or in \[0, 1\)",
        ),
        (
            "data.train_crop_fraction",
            1.5,
            r"config.data.train_crop_fraction = 1.5: must be in \[0, 1\]",
        ),
        (
            "eval.visibility_bins",
            (0.8, 0.5),
            r"config.eval.visibility_bins = \(0.8, 0.5\): must be edges increasing strictly",
        ),
        (
            "eval.visibility_bins",
            (0.5, 1.5),
            r"config.eval.visibility_bins = \(0.5, 1.5\): must be edges increasing strictly",
        ),
        (
            "eval.label_count_bins",
            (1, 4),
            r"config.eval.label_count_bins = \(1, 4\): must be integer edges increasing",
        ),
        (
            "eval.label_count_bins",
            (2.5, 4),
            r"config.eval.label_count_bins = \(2.5, 4\): must be integer edges increasing",
        ),
        (
            "eval.label_count_bins",
            (True, 4),
            r"config.eval.label_count_bins = \(True, 4\): must be integer edges increasing",
        ),
        (
            "data.targets.object_balance",
            -0.5,
            r"config.data.targets.object_balance = -0.5: must be >= 0",
        ),
    ],
)
def test_out_of_range_fields_name_the_field_and_the_rule(field, value, message):
    config = tiny.get_config()
    *sections, name = field.split(".")
    parent = config
    for section in sections:
        parent = parent[section]
    with parent.ignore_type():
        parent[name] = value
    with pytest.raises(ConfigError, match=message):
        check_config(config)


def test_no_steps_and_no_epochs():
    config = tiny.get_config()
    config.train.steps = 0
    with pytest.raises(ConfigError, match="config.train.steps = 0 and config.train.epochs = 0"):
        check_config(config)
    config.train.epochs = 2
    check_config(config)


@pytest.mark.parametrize("experiment", [tiny, quickstart, paper])
def test_shipped_experiments_pass(experiment):
    check_config(experiment.get_config())


def test_alternative_targets_need_them_in_the_targets_and_the_rule_assigner():
    config = tiny.get_config()
    config.loss.alternative_targets = True
    with pytest.raises(ConfigError, match=r"set config.data.targets.alternatives = True"):
        check_config(config)
    config.data.targets.alternatives = True
    check_config(config)
    config.loss.assigner = "tal"
    with pytest.raises(ConfigError, match=r"not config.loss.assigner = \"tal\""):
        check_config(config)


def test_object_balance_is_the_rule_assigners():
    config = tiny.get_config()
    config.data.targets.object_balance = 1.0
    check_config(config)
    config.loss.assigner = "tal"
    with pytest.raises(ConfigError, match=r"object_balance = 1.0 weighs the rule assigner"):
        check_config(config)
    config.data.targets.object_balance = 0.0
    check_config(config)
