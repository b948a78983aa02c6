"""The training loop end to end on the ``tiny`` experiment (real model, loss and pipeline).

Compiled programs go to a persistent XLA cache shared with the subprocesses,
so the run that is killed and the run that resumes it do not pay the compile again.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import tiny
from jgrasp.app import experiment
from jgrasp.ops import kernels as kernels_lib
from jgrasp.runtime import checkpoint, termination
from jgrasp.train import loop
from tests.helpers import train_data

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
STEPS = 8

pytestmark = pytest.mark.xdist_group("train_loop")


@pytest.fixture(scope="module")
def scratch():
    """A private temp dir: pytest's own basetemp is pruned by other concurrent pytest sessions."""
    path = tempfile.mkdtemp(prefix="jgrasp-train-test-")
    yield path
    shutil.rmtree(path, ignore_errors=True)


@pytest.fixture(scope="module")
def cache_dir():
    # Outside `scratch`: jax keeps writing to the cache dir after this module's teardown, so it must
    # outlive the module (content-addressed, so sharing it between runs is safe).
    path = os.path.join(tempfile.gettempdir(), "jgrasp-test-xla-cache")
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path


@pytest.fixture(scope="module")
def data_root(scratch):
    return train_data.write_dataset(os.path.join(scratch, "data"), size=64)


# kernels= of tiny_config -> (config.model.conv_impl, norm_impl, conv_precision)
KERNELS = {
    "xla": ("xla", "xla", "float32"),
    "native": ("onednn", "native", "float32"),
    "native_bf16conv": ("onednn", "native", "bfloat16"),
}


def tiny_config(data_root: str, workdir: str, num_workers: int = 0, kernels: str = "xla"):
    c = tiny.get_config()
    c.model.conv_impl, c.model.norm_impl, c.model.conv_precision = KERNELS[kernels]
    c.data.num_workers = num_workers
    c.data.root = data_root
    c.workdir = workdir
    c.train.steps = STEPS
    c.train.keep_last = STEPS  # keep every checkpoint: the resume test compares them step by step
    return c


def params_hash(params) -> str:
    h = hashlib.sha256()
    for path, leaf in sorted(
        jax.tree_util.tree_leaves_with_path(params), key=lambda kv: str(kv[0])
    ):
        h.update(str(path).encode())
        h.update(np.ascontiguousarray(leaf).tobytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def reference_run(cache_dir, data_root, scratch):
    workdir = os.path.join(scratch, "reference")
    result = experiment.train_and_evaluate(tiny_config(data_root, workdir))
    return workdir, result


def test_tiny_end_to_end_writes_everything_and_loads_back(reference_run):
    workdir, result = reference_run
    for name in (
        "config.json",
        "run_info.json",
        "dataset_manifest.json",
        "metrics.jsonl",
        "curves.png",
    ):
        assert os.path.exists(os.path.join(workdir, name)), name
    info = json.load(open(os.path.join(workdir, "run_info.json")))
    assert info["packages"]["jax"] == jax.__version__
    # What the config's kernels resolved to on this CPU (tiny_config names them all).
    assert info["kernels"] == {"conv": "xla", "norm": "xla", "conv_precision": "float32"}
    assert result["kernels"] == kernels_lib.Kernels()
    records = [json.loads(line) for line in open(os.path.join(workdir, "metrics.jsonl"))]
    train_steps = [r["step"] for r in records if "train/loss" in r]
    assert train_steps == [2, 4, 6, 8]
    assert all(np.isfinite(r["val/loss"]) for r in records if "val/loss" in r)
    steps = checkpoint.checkpoint_steps(workdir)
    kept = sorted(int(d) for d in os.listdir(os.path.join(workdir, "ckpt")) if d.isdigit())
    assert steps["latest"] == STEPS and kept == [2, 4, 6, 8]
    best = min(
        kept,
        key=lambda s: [r["val/loss"] for r in records if r["step"] == s and "val/loss" in r][0],
    )
    assert steps["best"] == best
    params, config = checkpoint.load_params(os.path.join(workdir, "ckpt", str(STEPS)))
    assert config.train.steps == STEPS and config.model.variant == "n"
    assert params_hash(params) == params_hash(result["layout"].unravel(result["state"].params))
    assert set(params) == set(
        result["layout"].unravel(result["state"].params)
    )  # the model's named tree
    with pytest.raises(FileNotFoundError, match="not a run directory"):
        checkpoint.load_params(os.path.join(workdir, "tb"))


def val_rows(workdir: str) -> list[dict]:
    with open(os.path.join(workdir, "metrics.jsonl")) as f:
        rows = [json.loads(line) for line in f]
    return [
        {k: v for k, v in r.items() if k == "step" or k.startswith("val/")}
        for r in rows
        if "val/loss" in r
    ]


def test_two_runs_are_bitwise_identical(reference_run, data_root, scratch, monkeypatch):
    reference_dir, reference = reference_run
    config = tiny_config(data_root, os.path.join(scratch, "again"))
    config.train.val_num_workers = 1  # validation through a grain worker: the same losses
    val_workers = []
    make_iterator = loop.pipeline.make_iterator

    def spy(cfg, split, **kwargs):
        if split == "val":
            val_workers.append(int(cfg.data.num_workers))
        return make_iterator(cfg, split, **kwargs)

    monkeypatch.setattr(loop.pipeline, "make_iterator", spy)
    again = loop.train(config)
    assert val_workers and set(val_workers) == {1}  # the worker path was taken
    assert params_hash(again["state"].params) == params_hash(reference["state"].params)
    assert params_hash(again["state"].opt_state) == params_hash(reference["state"].opt_state)
    assert val_rows(reference_dir) and val_rows(config.workdir) == val_rows(reference_dir)


@pytest.mark.parametrize("num_workers", [0, 1], ids=["in-process-data", "grain-worker"])
def test_sigkill_then_resume_ends_bitwise_equal(
    reference_run, data_root, cache_dir, scratch, num_workers
):
    """Killed and resumed (data read in-process or by a grain worker process) == uninterrupted."""
    reference_dir, reference = reference_run
    workdir = os.path.join(scratch, f"killed-{num_workers}")
    _kill_at_step_4_and_resume(reference_dir, reference, data_root, cache_dir, workdir, num_workers)


def test_native_kernels_train_reproducibly_through_a_kill_and_resume(
    reference_run, data_root, cache_dir, scratch
):
    """oneDNN convolutions and the native GroupNorm: an uninterrupted run == a killed (other
    process) and resumed one."""
    reference_dir = os.path.join(scratch, "native-reference")
    reference = loop.train(tiny_config(data_root, reference_dir, kernels="native"))
    _, xla = reference_run
    # Same function, other kernels: close to the XLA run, but not its bits (so they ran).
    assert params_hash(reference["state"].params) != params_hash(xla["state"].params)
    workdir = os.path.join(scratch, "native-killed")
    _kill_at_step_4_and_resume(
        reference_dir, reference, data_root, cache_dir, workdir, 0, kernels="native"
    )


def test_bfloat16_convolution_operands_train_reproducibly(data_root, scratch):
    """``conv_precision="bfloat16"``: two runs give the same bits, and not the float32 run's
    (the rounding ran). Resuming restores float32 state whatever the precision (the kill test
    above)."""
    runs = [
        loop.train(tiny_config(data_root, os.path.join(scratch, f"bf16conv-{i}"), kernels=kernels))[
            "state"
        ].params
        for i, kernels in enumerate(("native_bf16conv", "native_bf16conv", "native"))
    ]
    assert params_hash(runs[0]) == params_hash(runs[1])
    assert params_hash(runs[0]) != params_hash(runs[2])
    # The same function, rounded: Adam moves a parameter by about lr a step (a few lr at most),
    # so the two trajectories stay within a few lr x STEPS of each other.
    bound = 4 * STEPS * tiny.get_config().optim.lr
    for a, b in zip(jax.tree.leaves(runs[0]), jax.tree.leaves(runs[2]), strict=True):
        assert a.dtype == b.dtype == jnp.float32
        assert float(jnp.max(jnp.abs(a - b))) < bound


def _start_run(script: str, cache_dir: str, stderr) -> subprocess.Popen:
    """Runs ``script`` in a child Python in a process group of its own (its pid is the group's,
    so a signal to the group reaches its grain workers): CPU, the tests' compilation cache."""
    env = {
        **os.environ,
        "JAX_COMPILATION_CACHE_DIR": cache_dir,
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
        "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0",
        "JAX_PLATFORMS": "cpu",
    }
    return subprocess.Popen(
        [sys.executable, "-c", script],
        cwd=ROOT,
        env=env,
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=stderr,
    )


def test_sigterm_unwinds_the_run_and_its_grain_worker_exits(data_root, cache_dir, scratch):
    """``kill`` (SIGTERM) on a run with a grain worker: the run exits with status 143 through its
    ``finally`` blocks, and no process of its group is left (the signal's default action leaves
    the spawned worker running with no parent)."""
    workdir = os.path.join(scratch, "terminated")
    # The run signals itself as it starts to save step 4: a fixed point whatever the machine.
    script = (
        f"import os, signal, sys; sys.path.insert(0, {ROOT!r});"
        "from tests.test_train_loop import tiny_config; "
        "from jgrasp.runtime import checkpoint, termination; from jgrasp.train import loop;"
        "termination.exit_on_sigterm(); save = checkpoint.save\n"
        "def terminating_save(manager, step, *args, **kwargs):\n"
        "    save(manager, step, *args, **kwargs)\n"
        "    if step == 4: os.kill(os.getpid(), signal.SIGTERM)\n"
        "checkpoint.save = terminating_save\n"
        f"config = tiny_config({data_root!r}, {workdir!r}, 1)\n"
        "config.train.steps = 1000\n"
        "loop.train(config)"
    )
    # stderr to a file, not a pipe: an orphaned worker would hold a pipe open
    log = open(os.path.join(scratch, "terminated.log"), "w+b")  # noqa: SIM115
    proc = _start_run(script, cache_dir, stderr=log)

    def group() -> list[int]:
        pids = []
        for entry in os.listdir("/proc"):
            try:
                if entry.isdigit() and os.getpgid(int(entry)) == proc.pid:
                    pids.append(int(entry))
            except ProcessLookupError:
                pass
        return pids

    try:
        proc.wait(timeout=600)
        log.seek(0)
        assert proc.returncode == termination.SIGTERM_STATUS, log.read().decode()[-3000:]
        deadline = time.monotonic() + 60
        while group() and time.monotonic() < deadline:
            time.sleep(0.5)
        assert not group(), f"left running after SIGTERM: {group()}"
    finally:
        log.close()
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
    # the save in flight when the signal came finished
    assert os.path.isdir(os.path.join(workdir, "ckpt", "4")), os.listdir(
        os.path.join(workdir, "ckpt")
    )


def _kill_at_step_4_and_resume(
    reference_dir, reference, data_root, cache_dir, workdir, num_workers, kernels="xla"
):
    # The run kills itself (and its grain workers) as it starts to save step 4: a fixed point
    # whatever the machine's speed, after the step-4 metrics are logged and step 2 is on disk.
    script = (
        f"import os, signal, sys; sys.path.insert(0, {ROOT!r});"
        "from tests.test_train_loop import tiny_config; "
        "from jgrasp.runtime import checkpoint; from jgrasp.train import loop;"
        "save = checkpoint.save\n"
        "def killing_save(manager, step, *args, **kwargs):\n"
        "    if step == 4: os.killpg(os.getpgrp(), signal.SIGKILL)\n"
        "    save(manager, step, *args, **kwargs)\n"
        "checkpoint.save = killing_save\n"
        f"loop.train(tiny_config({data_root!r}, {workdir!r}, {num_workers}, {kernels!r}))"
    )
    # Own process group: the kill takes the run's grain worker processes with it (orphaned
    # workers of a SIGKILLed parent do not exit by themselves).
    proc = _start_run(script, cache_dir, stderr=subprocess.PIPE)
    try:
        _, stderr = proc.communicate(timeout=600)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        _, stderr = proc.communicate()
    stderr = stderr.decode()[-2000:]
    assert proc.returncode == -signal.SIGKILL, (
        f"the run was not killed (exit {proc.returncode}):\n{stderr}"
    )
    killed_at = checkpoint.checkpoint_steps(workdir)["latest"]
    assert killed_at == 2
    logged = [json.loads(line)["step"] for line in open(os.path.join(workdir, "metrics.jsonl"))]
    assert max(logged) == 4  # steps 3-4 were logged before the kill: the resume redoes them

    resumed = loop.train(tiny_config(data_root, workdir, num_workers, kernels))
    for step in range(killed_at, STEPS + 1, 2):  # the first step that differs, if any
        a, _ = checkpoint.load_params(
            os.path.join(reference_dir, "ckpt", str(step)), prefer_ema=False
        )
        b, _ = checkpoint.load_params(os.path.join(workdir, "ckpt", str(step)), prefer_ema=False)
        assert params_hash(a) == params_hash(b), (
            f"resumed from step {killed_at}, differs at step {step}"
        )
    assert params_hash(resumed["state"].params) == params_hash(reference["state"].params)
    assert int(resumed["state"].step) == STEPS
    # The redone steps are logged once: metrics.jsonl has each step once, in order.
    records = [json.loads(line) for line in open(os.path.join(workdir, "metrics.jsonl"))]
    train_steps = [r["step"] for r in records if "train/loss" in r]
    assert train_steps == sorted(set(train_steps)) and train_steps[-1] == STEPS


def test_crop_then_whole_frame_run_resumes_bitwise_across_the_switch(
    reference_run, data_root, scratch
):
    """``data.train_crop``: crops in steps 1-4 (first half), whole frames after; resumes exactly."""

    def config(workdir):
        c = tiny_config(data_root, workdir)
        c.data.train_crop = 32
        c.data.train_crop_fraction = 0.5
        return c

    assert loop.crop_batches(config("x"), STEPS) == 4
    full_dir = os.path.join(scratch, "crop")
    full = loop.train(config(full_dir))
    # The crops reached the model: not the whole-frame reference run.
    assert params_hash(full["state"].params) != params_hash(reference_run[1]["state"].params)
    # "Interrupted" after step 2 (crop phase): resume from a copy cut back to its step-2 checkpoint.
    cut_dir = os.path.join(scratch, "crop-cut")
    shutil.copytree(full_dir, cut_dir)
    for step in range(3, STEPS + 1):
        shutil.rmtree(os.path.join(cut_dir, "ckpt", str(step)), ignore_errors=True)
    resumed = loop.train(config(cut_dir))
    assert params_hash(resumed["state"].params) == params_hash(full["state"].params)
    assert params_hash(resumed["state"].opt_state) == params_hash(full["state"].opt_state)


def test_resumed_run_forgets_metrics_past_its_checkpoint(tmp_path):
    logger = loop._Logger(str(tmp_path), enabled=True)
    for step in (2, 4, 6):
        logger.write(step, {"train/loss": np.float32(step)})
    logger.drop_after(4)  # resumed from step 4: steps 5, 6 are redone and logged again
    logger.write(6, {"train/loss": np.float32(60.0)})
    logger.close()
    records = [json.loads(line) for line in open(tmp_path / "metrics.jsonl")]
    assert [(r["step"], r["train/loss"]) for r in records] == [(2, 2.0), (4, 4.0), (6, 60.0)]


def test_bfloat16_compute_trains_with_float32_state(reference_run, data_root, scratch):
    """Mixed precision (model.compute_dtype): bf16 compute, float32 params and optimiser state."""
    _, reference = reference_run
    config = tiny_config(data_root, os.path.join(scratch, "bf16"))
    config.model.compute_dtype = "bfloat16"
    config.train.evaluate_at_end = False
    result = loop.train(config)
    leaves = jax.tree.leaves((result["state"].params, result["state"].opt_state))
    assert all(np.asarray(x).dtype in (np.float32, np.int32) for x in leaves)
    assert all(np.isfinite(np.asarray(x)).all() for x in leaves)
    # bf16 really ran (not identical to float32) and trains like it (same loss to a few %).
    assert params_hash(result["state"].params) != params_hash(reference["state"].params)
    np.testing.assert_allclose(
        result["metrics"]["train/loss"], reference["metrics"]["train/loss"], rtol=0.05
    )


def test_dataset_from_other_scene_settings_is_used_with_a_warning(tmp_path, capsys):
    from data_pipeline.synth import fingerprint

    config = tiny.get_config()
    config.data.root = str(tmp_path)
    manifest = tmp_path / "manifest.json"
    manifest.write_text(json.dumps({"fingerprint": fingerprint.fingerprint(config)}))
    experiment.ensure_dataset(config)
    assert "warning" not in capsys.readouterr().out
    config.seed = 3  # the training seed is not a scene setting: no warning
    experiment.ensure_dataset(config)
    assert "warning" not in capsys.readouterr().out
    config.scenes.camera_height_m = (0.3, 0.4)
    experiment.ensure_dataset(config)
    out = capsys.readouterr().out
    assert "warning" in out and str(manifest) in out and fingerprint.fingerprint(config) in out
    assert sorted(os.listdir(tmp_path)) == ["manifest.json"]  # nothing generated, nothing deleted


def _records(root: str) -> dict:
    from data_pipeline.formats import native

    out = {}
    for split in native.SPLITS:
        src = native.NativeSource(root, split)
        for k in range(len(src)):
            rec = src[k]
            out[(split, k)] = {  # "source" names the folder read
                key: v.tobytes() if isinstance(v, np.ndarray) else v
                for key, v in rec.items()
                if key != "source"
            }
    return out


def test_smaller_dataset_of_the_same_settings_is_completed_and_a_larger_one_refused(
    tmp_path, capsys
):
    from data_pipeline.formats import native
    from data_pipeline.synth import generate
    from jgrasp.core import errors

    config = tiny.get_config()
    config.data.root = str(tmp_path / "grown")
    config.scenes.num_scenes = 4
    generate.generate_for_config(config)
    capsys.readouterr()
    config.scenes.num_scenes = 8  # scene i does not depend on the count: complete, keep the rest
    experiment.ensure_dataset(config)
    assert "holds 4 of its 8 scenes" in capsys.readouterr().out
    manifest = native.read_manifest(config.data.root)
    assert manifest["num_scenes_total"] == 8
    made = manifest["timings"]["shards_generated_last_run"]
    assert 0 < made < len(generate.plan_shards(8, int(config.scenes.shard_size)))
    # ... and the completed folder is the 8-scene dataset, record for record, prior included.
    fresh = tiny.get_config()
    fresh.data.root = str(tmp_path / "fresh")
    fresh.scenes.num_scenes = 8
    generate.generate_for_config(fresh)
    assert _records(config.data.root) == _records(fresh.data.root)
    np.testing.assert_array_equal(
        np.load(os.path.join(config.data.root, native.GRASP_PRIOR_FILE)),
        np.load(os.path.join(fresh.data.root, native.GRASP_PRIOR_FILE)),
    )
    experiment.ensure_dataset(config)  # complete now: nothing to do
    assert capsys.readouterr().out == ""
    config.scenes.num_scenes = 6
    with pytest.raises(errors.ConfigError, match=r"holds 8 scenes.*config.scenes.num_scenes = 6"):
        experiment.ensure_dataset(config)
    assert native.read_manifest(config.data.root)["num_scenes_total"] == 8  # nothing deleted


def test_interrupted_completion_never_reads_as_the_smaller_dataset(tmp_path, monkeypatch):
    from data_pipeline.formats import native
    from data_pipeline.synth import generate

    config = tiny.get_config()
    config.data.root = str(tmp_path)
    config.scenes.num_scenes = 4
    generate.generate_for_config(config)
    real = generate.generate_shard
    calls = []

    def killed_after_one(job):
        if calls:
            raise KeyboardInterrupt
        calls.append(job)
        return real(job)

    monkeypatch.setattr(generate, "generate_shard", killed_after_one)
    config.scenes.num_scenes = 8
    with pytest.raises(KeyboardInterrupt):
        experiment.ensure_dataset(config)
    monkeypatch.setattr(generate, "generate_shard", real)
    # The 4-scene manifest is gone with the shards it described: the next call cannot take the
    # half-grown folder for 4 scenes, it generates (here the 4 again, removing the extra shards).
    assert not os.path.exists(os.path.join(str(tmp_path), "manifest.json"))
    config.scenes.num_scenes = 4
    experiment.ensure_dataset(config)
    manifest = native.read_manifest(str(tmp_path))
    assert manifest["num_scenes_total"] == 4
    planned = {native.shard_path(str(tmp_path), s, k) for s, k, _ in generate.plan_shards(4, 2)}
    on_disk = {p for s in native.SPLITS for p in native.list_shards(str(tmp_path), s)}
    assert on_disk == planned


@pytest.mark.parametrize("host", [0, 1])
def test_every_host_reads_the_folder_before_host_0_writes_it(tmp_path, monkeypatch, host):
    """Two hosts: both take the same branch from the folder as it was, meet at the barrier
    between reading and writing and at the one after it; only host 0 generates."""
    from data_pipeline.synth import generate

    events = []
    monkeypatch.setattr(jax, "process_count", lambda: 2)
    monkeypatch.setattr(jax, "process_index", lambda: host)
    monkeypatch.setattr(
        experiment.multihost_utils, "sync_global_devices", lambda name: events.append(name)
    )
    monkeypatch.setattr(generate, "generate_for_config", lambda c: events.append("generate"))
    config = tiny.get_config()
    config.data.root = str(tmp_path)
    experiment.ensure_dataset(config)
    generated = ["generate"] if host == 0 else []
    assert events == ["dataset read", *generated, "dataset ready"]


# --------------------------------------------------------------------------------------------
# Start-up checks: wrong runs stop with one line instead of training garbage or doing nothing


def _copy_of_reference(reference_run, scratch, name):
    path = os.path.join(scratch, name)
    shutil.rmtree(path, ignore_errors=True)
    shutil.copytree(reference_run[0], path)
    return path


def test_steps_below_the_last_checkpoint_is_an_error_and_equal_says_so(
    reference_run, data_root, scratch, capsys
):
    from jgrasp.core.errors import ConfigError

    workdir = _copy_of_reference(reference_run, scratch, "already")
    config = tiny_config(data_root, workdir)
    config.train.steps = 6
    with pytest.raises(ConfigError, match=r"already trained to step 8, past this config's 6 steps"):
        loop.train(config)
    result = loop.train(tiny_config(data_root, workdir))
    assert (
        f"{workdir}: already trained to step 8 (config.train.steps); nothing to train"
        in capsys.readouterr().out
    )
    assert params_hash(result["state"].params) == params_hash(reference_run[1]["state"].params)
    # Nothing trained: the last logged window and val pass stand for the run (a sweep's row).
    for part in ("metrics", "val"):
        expected = reference_run[1][part]
        assert expected and set(result[part]) == set(expected), part
        for k, v in expected.items():
            np.testing.assert_allclose(result[part][k], np.asarray(v), rtol=1e-6, err_msg=k)


def test_changed_config_on_resume_is_one_visible_line(reference_run, data_root, scratch, capsys):
    workdir = _copy_of_reference(reference_run, scratch, "changed")
    config = tiny_config(data_root, workdir)
    config.optim.weight_decay = 1e-3
    config.data.num_workers = 0
    loop.train(config)
    lines = [line for line in capsys.readouterr().err.splitlines() if "differs" in line]
    assert lines == [
        f"warning: resuming {workdir} with a config that differs from its config.json in: "
        "optim.weight_decay 0.0005 -> 0.001"
    ]


def test_another_experiments_workdir_and_an_unwritable_one(
    reference_run, data_root, scratch, tmp_path, monkeypatch
):
    from jgrasp.core.errors import CheckpointError

    config = tiny_config(data_root, reference_run[0])
    config.name = "quickstart"
    with pytest.raises(
        CheckpointError,
        match=r"holds a run of experiment 'tiny', not 'quickstart': set "
        r"--config.workdir to another folder",
    ):
        loop.train(config)
    (tmp_path / "file").write_text("")
    with pytest.raises(CheckpointError, match=r"file/run: cannot create the run folder"):
        checkpoint.check_workdir(str(tmp_path / "file" / "run"), config)
    monkeypatch.setattr(
        checkpoint.os, "access", lambda path, mode: False
    )  # root ignores chmod: pretend
    with pytest.raises(
        CheckpointError, match=r"the run folder is not writable: set --config.workdir"
    ):
        checkpoint.check_workdir(str(tmp_path), config)


def test_a_busy_workdir_stops_a_second_make_train_before_its_dataset(
    data_root, tmp_path, monkeypatch
):
    from jgrasp.runtime import folder_lock

    workdir = str(tmp_path / "busy")
    started = []
    monkeypatch.setattr(experiment, "ensure_dataset", lambda config: started.append("data"))
    monkeypatch.setattr(experiment.loop, "train", lambda config: started.append("train"))
    with folder_lock.hold(workdir, "training", "wait"):
        with pytest.raises(
            folder_lock.FolderInUse,
            match=rf"{re.escape(workdir)}: another jgrasp process is training in this folder \(pid "
            rf"{os.getpid()} .*\): wait for it to end or stop it \(the run resumes from its "
            r"last checkpoint\), or set --config.workdir to another folder",
        ):
            experiment.train_and_evaluate(tiny_config(data_root, workdir))
    assert not started
    config = tiny_config(data_root, workdir)
    config.train.evaluate_at_end = False
    monkeypatch.setattr(
        experiment.loop, "train", lambda config: started.append("train") or {"val": {}}
    )
    experiment.train_and_evaluate(config)  # the folder free again
    assert started == ["data", "train"]


def test_labels_that_never_land_in_the_image_stop_the_run(cache_dir, scratch):
    """Labels at the wrong scale give no positive targets and a low loss that looks like success."""
    from jgrasp.core.errors import UserError

    root = train_data.write_dataset(os.path.join(scratch, "data-missed"), size=64, shift=3.0)
    config = tiny_config(root, os.path.join(scratch, "missed"))
    with pytest.raises(
        UserError, match=r"the first 2 batches from .*data-missed have no positive targets"
    ):
        loop.train(config)
    assert (
        checkpoint.checkpoint_steps(config.workdir)["latest"] is None
    )  # stopped before the first save
