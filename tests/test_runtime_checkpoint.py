"""Checkpoint retention (last N + best), loading for eval/export, run files."""

from __future__ import annotations

import json
import os

import flax.linen as nn
import grain
import jax
import ml_collections
import numpy as np
import pytest

from jgrasp.core import grid
from jgrasp.ops import cpu, kernels
from jgrasp.runtime import checkpoint
from jgrasp.train import config as train_config
from jgrasp.train import state as st
from jgrasp.train.layout import ParamLayout
from tests.helpers import train_standin as ts

LAYOUT = ParamLayout.of_model(ts.TinyDetector(), (ts.SIZE, ts.SIZE, 3))


def _host_state(seed: int, ema: bool = False):
    """A fresh flat host TrainState of the stand-in model."""
    model = ts.TinyDetector()
    optimizer = st.make_optimizer(ts.optim_cfg(), 10)
    s = st.create_train_state(
        model, optimizer, jax.random.key(seed), (ts.SIZE, ts.SIZE, 3), ts.loss_cfg(), ema=ema
    )
    return jax.device_get(s)


def _config(tmp_path, keep_last=2):
    c = ml_collections.ConfigDict(
        {
            "train": train_config.train_default(),
            "optim": train_config.optim_default(),
            "data": {"root": str(tmp_path / "no-data")},
            "name": "t",
        }
    )
    c.train.keep_last = keep_last
    return c


def test_keeps_last_n_and_best_and_load_params_picks_best(tmp_path):
    config = _config(tmp_path)
    workdir = str(tmp_path / "run")
    checkpoint.write_run_files(workdir, config)
    states = {step: _host_state(step) for step in (2, 4, 6, 8, 10)}
    iterator = iter(grain.MapDataset.range(100).to_iter_dataset())
    val = {2: 3.0, 4: 1.0, 8: 2.0}  # steps 6 and 10 had no validation
    with checkpoint.make_manager(workdir, config.train) as manager:
        for step, s in states.items():
            next(iterator)
            checkpoint.save(
                manager, step, s, LAYOUT, iterator, {"val/loss": val[step]} if step in val else None
            )
    kept = sorted(int(d) for d in os.listdir(os.path.join(workdir, "ckpt")) if d.isdigit())
    assert kept == [4, 8, 10]  # last 2 (8, 10) + best (4)
    assert checkpoint.checkpoint_steps(workdir) == {"latest": 10, "best": 4}
    from jgrasp.eval.run import default_checkpoint

    config.workdir = workdir
    assert default_checkpoint(config) == os.path.join(
        workdir, "ckpt", "4"
    )  # best by val, not latest
    params, loaded_config = checkpoint.load_params(workdir)
    # Checkpoints hold the model's named tree, not the flat training layout.
    assert jax.tree.structure(params) == jax.tree.structure(LAYOUT.unravel(states[4].params))
    for a, b in zip(
        jax.tree.leaves(params), jax.tree.leaves(LAYOUT.unravel(states[4].params)), strict=True
    ):
        np.testing.assert_array_equal(a, b)
    assert loaded_config.train.keep_last == 2
    params10, _ = checkpoint.load_params(os.path.join(workdir, "ckpt", "10"))
    for a, b in zip(
        jax.tree.leaves(params10), jax.tree.leaves(LAYOUT.unravel(states[10].params)), strict=True
    ):
        np.testing.assert_array_equal(a, b)
    # Restoring the latest gives back the state and the data position.
    fresh = iter(grain.MapDataset.range(100).to_iter_dataset())
    with checkpoint.make_manager(workdir, config.train) as manager:
        restored, step = checkpoint.restore_latest(manager, _host_state(0), LAYOUT, fresh)
    assert step == 10 and next(fresh) == 5
    assert isinstance(restored, st.TrainState)
    for a, b in zip(jax.tree.leaves(restored), jax.tree.leaves(states[10]), strict=True):
        np.testing.assert_array_equal(a, b)  # back in the flat layout, bit for bit


def test_load_params_prefers_ema(tmp_path):
    config = _config(tmp_path)
    workdir = str(tmp_path / "run")
    checkpoint.write_run_files(workdir, config)
    s = _host_state(0, ema=True)
    s = s.replace(ema_params=jax.tree.map(lambda p: p + 1.0, s.params))
    with checkpoint.make_manager(workdir, config.train) as manager:
        checkpoint.save(manager, 1, s, LAYOUT)
    ema, _ = checkpoint.load_params(workdir)
    raw, _ = checkpoint.load_params(workdir, prefer_ema=False)
    leaf = jax.tree.leaves(LAYOUT.unravel(s.params))[0]
    np.testing.assert_array_equal(jax.tree.leaves(ema)[0], leaf + 1.0)
    np.testing.assert_array_equal(jax.tree.leaves(raw)[0], leaf)


def test_load_params_errors_name_the_path(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such run"):
        checkpoint.load_params(str(tmp_path / "missing"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="not a run directory"):
        checkpoint.load_params(str(tmp_path / "empty"))
    config = _config(tmp_path)
    workdir = str(tmp_path / "run")
    checkpoint.write_run_files(workdir, config)
    os.makedirs(os.path.join(workdir, "ckpt"))
    with pytest.raises(FileNotFoundError, match="no complete checkpoint"):
        checkpoint.load_params(workdir)


def test_run_files_record_config_versions_and_manifest(tmp_path):
    config = _config(tmp_path)
    os.makedirs(config.data.root)
    with open(os.path.join(config.data.root, "manifest.json"), "w") as f:
        json.dump({"name": "x", "num_scenes": 3}, f)
    workdir = str(tmp_path / "run")
    checkpoint.write_run_files(workdir, config)
    assert checkpoint.read_config(workdir).train.keep_last == config.train.keep_last
    info = json.load(open(os.path.join(workdir, "run_info.json")))
    assert info["packages"]["optax"] and "git_commit" in info
    assert info["cpu"] == cpu.describe() and info["cpu"]["model"]  # which machine a time is from
    assert json.load(open(os.path.join(workdir, "dataset_manifest.json")))["num_scenes"] == 3
    assert "kernels" not in info
    checkpoint.write_run_files(workdir, config, kernels.Kernels("onednn", "native", "bfloat16"))
    info = json.load(open(os.path.join(workdir, "run_info.json")))
    assert info["kernels"] == {"conv": "onednn", "norm": "native", "conv_precision": "bfloat16"}


class _RenamedDetector(nn.Module):
    """The stand-in with its first conv renamed: a checkpoint of TinyDetector no longer fits."""

    @nn.compact
    def __call__(self, images):
        x = nn.gelu(nn.Conv(4, (3, 3), strides=(2, 2), name="renamed")(images))
        x = nn.Conv(grid.num_channels(ts.NUM_CLASSES), (3, 3), strides=(4, 4))(x)
        raw = x.reshape(x.shape[0], -1, grid.num_channels(ts.NUM_CLASSES))
        return raw, {"attention": jax.nn.sigmoid(raw[..., 0])}


def test_resume_into_another_model_names_the_checkpoint(tmp_path):
    config = _config(tmp_path)
    workdir = str(tmp_path / "run")
    with checkpoint.make_manager(workdir, config.train) as manager:
        checkpoint.save(manager, 3, _host_state(0), LAYOUT)
    model = _RenamedDetector()
    layout = ParamLayout.of_model(model, (ts.SIZE, ts.SIZE, 3))
    optimizer = st.make_optimizer(ts.optim_cfg(), 10)
    template = jax.device_get(
        st.create_train_state(
            model, optimizer, jax.random.key(0), (ts.SIZE, ts.SIZE, 3), ts.loss_cfg(), ema=False
        )
    )
    with checkpoint.make_manager(workdir, config.train) as manager:
        with pytest.raises(ValueError, match=r"ckpt/3: cannot resume from this checkpoint") as info:
            checkpoint.restore_latest(manager, template, layout)
    message = str(info.value)
    assert (
        "only in the checkpoint: params.Conv_1" in message
        and "only in this run: params.renamed" in message
    )
    assert "new config.workdir" in message


# --------------------------------------------------------------------------------------------
# Integrity: digests, finiteness, a resume that falls back past a damaged checkpoint


def _saved_run(tmp_path, steps=(2, 4), state_fn=None):
    config = _config(tmp_path, keep_last=5)
    workdir = str(tmp_path / "run")
    checkpoint.write_run_files(workdir, config)
    iterator = iter(grain.MapDataset.range(100).to_iter_dataset())
    states = {}
    with checkpoint.make_manager(workdir, config.train) as manager:
        for step in steps:
            next(iterator)
            states[step] = (state_fn or _host_state)(step)
            checkpoint.save(manager, step, states[step], LAYOUT, iterator)
    return config, workdir, states


def _damage_arrays(step_dir):
    """Flips 8 bytes in the middle of every data file of the checkpoint's state item."""
    files = [
        os.path.join(root, f)
        for root, _, names in os.walk(os.path.join(step_dir, "state"))
        for f in names
        if os.path.basename(root) == "d"
    ]
    assert files
    for path in files:
        data = bytearray(open(path, "rb").read())
        for i in range(len(data) // 2, len(data) // 2 + 8):
            data[i] ^= 0xFF
        open(path, "wb").write(bytes(data))


def test_checkpoint_carries_a_digest_of_every_array(tmp_path):
    _, workdir, states = _saved_run(tmp_path, steps=(2,))
    digest = json.load(open(os.path.join(workdir, "ckpt", "2", "digest", "metadata")))
    tree = LAYOUT.tree_state(states[2])
    assert digest == checkpoint.state_digest(tree)
    assert {"params.Conv_1.kernel", "step"} <= set(digest) and len(digest) == len(
        jax.tree.leaves(tree)
    )


def test_a_wrong_digest_names_the_checkpoint_and_the_array(tmp_path):
    from jgrasp.core.errors import CorruptCheckpointError

    _, workdir, _ = _saved_run(tmp_path, steps=(2,))
    path = os.path.join(workdir, "ckpt", "2", "digest", "metadata")
    digest = json.load(open(path))
    digest["params.Conv_1.kernel"] = "0" * 64
    json.dump(digest, open(path, "w"))
    with pytest.raises(
        CorruptCheckpointError,
        match=r"ckpt/2: checkpoint is corrupt: array params\.Conv_1\.kernel "
        r"does not match the digest",
    ):
        checkpoint.load_params(workdir)


def test_flipped_bytes_or_a_truncated_file_fail_to_load(tmp_path):
    from jgrasp.core.errors import CorruptCheckpointError

    _, workdir, _ = _saved_run(tmp_path, steps=(2,))
    step_dir = os.path.join(workdir, "ckpt", "2")
    _damage_arrays(step_dir)
    with pytest.raises(
        CorruptCheckpointError, match=r"ckpt/2: checkpoint (is corrupt|cannot be read)"
    ):
        checkpoint.load_params(workdir)
    _, workdir, _ = _saved_run(tmp_path / "b", steps=(2,))
    for root, _, names in os.walk(os.path.join(workdir, "ckpt", "2", "state")):
        for f in names:
            if os.path.basename(root) == "d":
                p = os.path.join(root, f)
                open(p, "r+b").truncate(os.path.getsize(p) // 2)
    with pytest.raises(
        CorruptCheckpointError, match=r"ckpt/2: checkpoint cannot be read, truncated or corrupt"
    ):
        checkpoint.load_params(workdir)


def test_non_finite_parameters_are_refused(tmp_path):
    from jgrasp.core.errors import CorruptCheckpointError

    def with_nan(step):
        s = _host_state(step)
        tree = jax.tree.map(np.array, LAYOUT.unravel(s.params))
        tree["Conv_1"]["kernel"].flat[3] = np.nan  # as a diverged or bit-flipped run would have it
        return s.replace(params=LAYOUT.ravel(tree))

    _, workdir, _ = _saved_run(tmp_path, steps=(2,), state_fn=with_nan)
    with pytest.raises(
        CorruptCheckpointError,
        match=r"ckpt/2: checkpoint is corrupt: array params\.Conv_1\.kernel "
        r"has 1 non-finite values",
    ):
        checkpoint.load_params(workdir)


def test_resume_falls_back_to_the_previous_intact_checkpoint(tmp_path, capsys):
    config, workdir, states = _saved_run(tmp_path, steps=(2, 4))
    _damage_arrays(os.path.join(workdir, "ckpt", "4"))
    fresh = iter(grain.MapDataset.range(100).to_iter_dataset())
    with checkpoint.make_manager(workdir, config.train) as manager:
        restored, step = checkpoint.restore_latest(manager, _host_state(0), LAYOUT, fresh)
        assert manager.all_steps() == [2]
    assert step == 2 and next(fresh) == 1  # step 2's data position, not step 4's
    for a, b in zip(jax.tree.leaves(restored), jax.tree.leaves(states[2]), strict=True):
        np.testing.assert_array_equal(a, b)
    err = capsys.readouterr().err
    assert (
        "warning: " in err
        and "ckpt/4: checkpoint" in err
        and "resuming from the checkpoint before it" in err
    )
    assert os.path.isdir(os.path.join(workdir, "ckpt_corrupt", "4"))
    # Nothing intact left: one clear error, not a silent fresh start.
    _damage_arrays(os.path.join(workdir, "ckpt", "2"))
    from jgrasp.core.errors import CheckpointError

    with checkpoint.make_manager(workdir, config.train) as manager:
        with pytest.raises(CheckpointError, match="no intact checkpoint left"):
            checkpoint.restore_latest(manager, _host_state(0), LAYOUT, fresh)
