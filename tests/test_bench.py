"""The benchmarks' inputs: their configs, the train step's synthetic batch, the batch drawing."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import jax
import ml_collections
import numpy as np
import pytest

from data_pipeline import config as data_config
from data_pipeline import pipeline
from data_pipeline.synth.rectangles import synthetic_samples
from experiments import tiny
from jgrasp.bench import data as bench_data
from jgrasp.bench import feed as bench_feed
from jgrasp.bench import train as bench_train
from jgrasp.runtime import config_check
from tests.helpers import train_data


@pytest.mark.parametrize(
    "config",
    [
        bench_train.bench_config("s", 320, 8, 1000),
        bench_train.bench_config("n", 192, 8, 1000, fast_compile=True),
        bench_train.seeds_config(10),
    ],
    ids=["s320", "n192-fast", "seeds"],
)
def test_bench_configs_pass_the_config_check(config):
    config_check.check_config(config)


def test_synthetic_batch_has_the_pipeline_batch_layout():
    """The train benchmarks time the step on this batch: it must be what the pipeline feeds it."""
    config = bench_train.bench_config("n", 64, 2, 10)
    config.data.root = "/nonexistent-dataset"  # no grasp_prior.npy: uniform prior
    real = next(
        pipeline.make_iterator(config, "train", train=True, source=synthetic_samples(2, 48, 64))
    )
    fake = bench_train.synthetic_batch(config, np.random.default_rng(0))
    real = {"image": real["image"], "targets": real["targets"]}

    def layout(tree):
        return jax.tree.map(lambda x: (np.shape(x), np.asarray(x).dtype), tree)

    assert layout(fake) == layout(real)
    assert fake["image"].shape[-1] == data_config.image_shape(config.data)[-1] == 6


def test_throughput_of_vmapped_seeds_counts_every_replica_and_reports_the_cores():
    """``--replicas``: the timed step is a sweep group's (a replica axis on state and batch,
    each replica its own batch), and its images/s count every replica's images."""
    config = bench_train.seeds_config(10)
    out = bench_train.compile_time(config, replicas=2)
    images = np.asarray(out["batch"]["image"])[0]  # the one device's share: [R, B, S, S, C]
    assert images.shape[:2] == (2, config.data.batch_size)
    assert not np.array_equal(images[0], images[1])
    assert jax.tree.leaves(out["state"].params)[0].shape[:2] == (1, 2)  # [devices, R, ...]
    r = bench_train.throughput(config, steps=2, replicas=2, compiled=out)
    assert r["images_per_s"] == pytest.approx(2 * config.data.batch_size / r["step_s"])
    assert r["cores_busy"] > 0 and r["page_faults_per_step"] >= 0 and r["kernel_s_per_step"] >= 0


def test_interleaved_throughput_times_each_config_once_per_round_in_alternating_order(
    monkeypatch,
):
    """``--rounds``: every config is timed once per round, the order reversed every other
    round, and images/s comes from the median round."""
    configs = {"a": bench_train.seeds_config(10), "b": bench_train.seeds_config(10)}
    configs["b"].data.batch_size = 4
    order, walls, real = [], {"a": [], "b": []}, bench_train._time_steps

    def spy(out, steps):
        r = real(out, steps)
        if steps == 3:  # the timed rounds, not the warm-up step
            name = next(n for n, c in configs.items() if c is out["config"])
            order.append(name)
            walls[name].append(r["wall_s"] / steps)
        return r

    real_compile = bench_train.compile_time

    def compile_time(config, replicas=0):
        return {**real_compile(config, replicas), "config": config}

    monkeypatch.setattr(bench_train, "_time_steps", spy)
    monkeypatch.setattr(bench_train, "compile_time", compile_time)
    results = bench_train.interleaved_throughput(configs, steps=3, rounds=3)
    assert order == ["a", "b", "b", "a", "a", "b"]
    for name, r in results.items():
        assert r["rounds_step_s"] == pytest.approx(walls[name])  # each round's own timing
        assert r["step_s"] == pytest.approx(float(np.median(walls[name])))
        batch = configs[name].data.batch_size
        assert r["images_per_s"] == pytest.approx(batch / r["step_s"])


def test_round_ratio_takes_the_per_round_ratios_where_rounds_were_shared():
    fast = {"images_per_s": 8 / 0.2, "rounds_step_s": [0.2, 0.1, 0.3, 0.2]}
    slow = {"images_per_s": 8 / 0.5, "rounds_step_s": [0.5, 0.4, 0.6, 0.3]}
    r = bench_train.round_ratio(fast, slow)
    assert r["ratio"] == pytest.approx(2.5)
    per_round = np.array([2.5, 4.0, 2.0, 1.5])  # 0.5/0.2, 0.4/0.1, 0.6/0.3, 0.3/0.2
    assert r["per_round_median"] == pytest.approx(np.median(per_round))
    assert r["per_round_q25"] == pytest.approx(np.quantile(per_round, 0.25))
    assert r["per_round_q75"] == pytest.approx(np.quantile(per_round, 0.75))
    single = bench_train.round_ratio({"images_per_s": 10.0}, {"images_per_s": 4.0})
    assert single == {"ratio": 2.5}


def test_draw_batch_writes_a_png(tmp_path):
    c = ml_collections.ConfigDict({"seed": 0})
    c.data = data_config.default()
    c.data.root = "/nonexistent-dataset"
    c.data.image_size = 64
    c.data.batch_size = 2
    batch = next(
        pipeline.make_iterator(c, "train", train=True, source=synthetic_samples(4, 48, 64))
    )
    bench_data.draw_batch(batch, str(tmp_path / "batch.png"), rows=2)
    assert (tmp_path / "batch.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_stage_costs_cover_the_sample_path_for_both_cache_arms(tmp_path):
    root = train_data.write_dataset(str(tmp_path / "data"), size=64)
    costs = bench_data.stage_costs(root, size=64, crop=32, samples=4, batch_size=2)
    off, first, on = (costs[arm] for arm in (bench_data._OFF, bench_data._BUILD, bench_data._ON))
    assert costs["identical"] is True
    assert "read: decode-cache load" not in off and "read: decode-cache write" in first
    assert on["read: decode-cache load"] > 0 and "read: decode-cache write" not in on
    for arm in (off, first, on):
        assert {"warp: RGB", "Eq. 1: M_e", "targets: encode", bench_data._BATCH} <= arm.keys()
        parts = sum(ms for stage, ms in arm.items() if stage != bench_data._TOTAL)
        assert arm[bench_data._TOTAL] == pytest.approx(parts)
    assert not os.path.exists(os.path.join(root, "decode_cache"))  # a temporary one was used


def test_children_cpu_counts_a_busy_child_and_not_an_idle_one():
    busy = (
        "import time\nt = time.process_time()\n"
        "while time.process_time() - t < 0.4: pass\ntime.sleep(30)"
    )
    before = bench_feed.children_cpu_s()
    with subprocess.Popen([sys.executable, "-c", busy]) as child:
        try:
            deadline = time.monotonic() + 60
            while bench_feed.children_cpu_s() - before < 0.35 and time.monotonic() < deadline:
                time.sleep(0.1)
            assert bench_feed.children_cpu_s() - before >= 0.35
            assert bench_feed.children_cpu_s(parent=child.pid) == 0.0  # it has no children
        finally:
            child.kill()


def test_feed_costs_time_every_feed_on_the_experiments_step(tmp_path):
    config = tiny.get_config()
    config.data.root = train_data.write_dataset(str(tmp_path / "data"), size=64)
    config.data.train_crop = 32
    costs = bench_feed.feed_costs(config, rounds=2, steps=2, warmup=1)
    for feed in bench_feed.FEEDS:
        c = costs[feed]
        assert len(c["rounds_ms"]) == 2 and all(ms > 0 for ms in c["rounds_ms"])
        assert c["ms_per_step"] == pytest.approx(np.median(c["rounds_ms"]))
        assert c["process_cpu_ms_per_step"] > 0
    assert costs["pipeline_over_reused"] == pytest.approx(
        costs["pipeline"]["ms_per_step"] / costs["reused"]["ms_per_step"]
    )


def test_feed_flags_take_an_experiment_file_beside_the_clis_global_flags():
    from jgrasp.app import cli  # noqa: F401  (defines --config in absl's global registry)

    fv = bench_feed.parse_flags(
        ["feed", "--config=experiments/tiny.py", "--config.data.train_crop=32", "--rounds=2"]
    )
    assert fv.config.name == tiny.get_config().name and fv.config.data.train_crop == 32
    assert fv.rounds == 2 and fv.steps == 30
    with pytest.raises(SystemExit, match="--config"):
        bench_feed.parse_flags(["feed"])
