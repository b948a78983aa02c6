"""The stream runner: release rules end to end, logs, feedback, overload, and the real Predictor."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from jgrasp.system import config as system_config
from jgrasp.system import packet as packet_lib
from jgrasp.system import runner
from tests.helpers import system_standin as st

GRASP = (40.0, 24.0, 8.0, 4.0, 0.3)  # px; opening 8 px = 0.06 m at 0.6 m with f = 80 px
FALSE_POSITIVE = (16.0, 48.0, 8.0, 4.0, -0.5)


def _cfg():
    return system_config.get_config()


def _lines(path):
    with open(path, encoding="utf-8") as f:
        return [json.loads(line) for line in f]


def test_one_target_released_once_at_the_known_point(tmp_path):
    cfg = _cfg()
    pred = st.FixedPredictor([GRASP], [3], [0.9], extra_on_first=FALSE_POSITIVE)
    source = st.TableSource(8)
    res = runner.run(source, pred, cfg, str(tmp_path), progress=False)
    s = res.summary
    assert source.closed
    assert s["frames_read"] == s["frames_processed"] == 8
    # Released on the frame of its min_hits-th match, then held back: no executor answered.
    assert len(res.packets) == 1
    p = res.packets[0]
    assert p.frame_id == cfg.check.min_hits - 1
    np.testing.assert_allclose(p.position, st.pixel_to_table(GRASP[0], GRASP[1]), atol=1e-6)
    assert p.yaw == pytest.approx(-GRASP[4], abs=1e-6)  # base y = -image y: the angle flips sign
    assert p.opening == pytest.approx(GRASP[2] / st.FOCAL_PX * st.HEIGHT_M, rel=1e-6)
    assert p.class_name == "block" and p.cls == 3
    assert s["reasons"][runner.AWAITING_FEEDBACK] == 8 - cfg.check.min_hits
    # The one-frame false positive (track 1) is never released; it never reaches the check twice.
    rej = _lines(tmp_path / "rejections.jsonl")
    assert {r["track_id"] for r in rej if r["reason"] == "too_few_frames"} == {0, 1}
    assert sum(1 for r in rej if r["track_id"] == 1) == 1
    # Every log agrees with the summary.
    pk = _lines(tmp_path / "packets.jsonl")
    assert (
        len(pk) == 1
        and packet_lib.from_json(json.dumps({k: v for k, v in pk[0].items() if k != "source_id"}))
        == p
    )
    assert len(rej) == sum(v for k, v in s["reasons"].items() if k != "released")
    assert s["reasons"]["released"] == 1
    assert len(_lines(tmp_path / "frames.jsonl")) == 8
    with open(tmp_path / "stats.json", encoding="utf-8") as f:
        assert json.load(f)["packets"] == 1
    assert s["latency_s"]["total_s"]["n"] == 8
    assert (
        s["cost"] is None and "jitter" in s["cost_missing"]
    )  # no feedback: Eq. 17 cannot be scored
    # Cache: 9 detections entered the buffer; those of frames 3..7 updated a confirmed track.
    assert s["cache_hit_rate"] == pytest.approx(5 / 9)


def test_module_switches_of_the_ablation(tmp_path):
    cfg = _cfg()
    cfg.stream.use_buffer = False
    cfg.stream.use_check = False
    pred = st.FixedPredictor([GRASP], [3], [0.9], extra_on_first=FALSE_POSITIVE)
    res = runner.run(st.TableSource(4), pred, cfg, str(tmp_path / "off"), progress=False)
    # Without buffer and check the one-frame false positive goes out at once, with the target.
    assert sorted((p.frame_id, p.track_id) for p in res.packets) == [(0, 0), (0, 1)]
    cfg = _cfg()
    cfg.stream.use_feedback = False
    res = runner.run(
        st.TableSource(6),
        st.FixedPredictor([GRASP], [0], [0.9]),
        cfg,
        str(tmp_path / "nofb"),
        executors=[st.AnswerAll("collision")],
        progress=False,
    )
    assert res.summary["feedback"]["collision"] == len(res.packets) == 4
    assert res.summary["thresholds"]["score_threshold"] == cfg.check.min_score
    assert all(not r["changed"] for r in res.feedback)


def test_depth_hole_gives_no_packet(tmp_path):
    pred = st.FixedPredictor([GRASP], [0], [0.9])
    res = runner.run(
        st.TableSource(6, hole=lambda k: True, hole_at=GRASP[:2]),
        pred,
        _cfg(),
        str(tmp_path),
        progress=False,
    )
    assert res.packets == []
    assert res.summary["reasons"]["depth_invalid"] == 6 - _cfg().check.min_hits + 1
    assert not os.path.getsize(tmp_path / "packets.jsonl")


def test_feedback_moves_thresholds_and_frees_the_target(tmp_path):
    cfg = _cfg()
    pred = st.FixedPredictor([GRASP], [0], [0.9])
    ex = st.AnswerAll("miss")
    res = runner.run(st.TableSource(8), pred, cfg, str(tmp_path), executors=[ex], progress=False)
    s = res.summary
    # Answered at once, so the target is re-released on every frame after min_hits.
    assert len(res.packets) == len(ex.published) == 8 - cfg.check.min_hits + 1
    n = len(res.packets)
    assert s["feedback"]["miss"] == n and s["executed"] == n
    want = min(cfg.check.min_score + n * cfg.feedback.miss[0], cfg.feedback.score_range[1])
    assert s["thresholds"]["score_threshold"] == pytest.approx(want)
    assert s["thresholds"]["priority_boost"]["cam0"] == pytest.approx(
        min(n * cfg.feedback.miss[2], cfg.feedback.priority_boost_max)
    )
    fb = _lines(tmp_path / "feedback.jsonl")
    assert len(fb) == n and all(r["result"] == "miss" for r in fb)
    assert fb[0]["changed"]["score_threshold"] == pytest.approx(
        [cfg.check.min_score, cfg.check.min_score + cfg.feedback.miss[0]]
    )
    # Every grasp failed: Eq. 17's failure term is 1, and every packet was called.
    assert (
        s["cost"]["p_succ"] == 0.0
        and s["cost"]["term_failure"] == 1.0
        and s["cost"]["r_call"] == 1.0
    )
    assert 0.0 <= s["cost"]["J_sys"] <= 1.0


def test_bad_frame_is_dropped_and_counted(tmp_path):
    class Gray(st.TableSource):
        def read(self, now):
            f = super().read(now)
            if f is not None and f.frame_id == 1:
                import dataclasses

                f = dataclasses.replace(f, rgb=f.rgb[..., 0])
            return f

    res = runner.run(
        Gray(4), st.FixedPredictor([GRASP], [0], [0.9]), _cfg(), str(tmp_path), progress=False
    )
    assert res.summary["drops"][runner.BAD_FRAME] == 1
    assert res.summary["frames_processed"] == 3
    bad = [r for r in _lines(tmp_path / "frames.jsonl") if r.get("dropped")]
    assert len(bad) == 1 and "table frame 1" in bad[0]["error"] and "[H, W, 3]" in bad[0]["error"]


def test_overload_bounded_queue_stale_dropped_no_packet_from_invalid_depth(tmp_path):
    """Frames arrive twice as fast as inference (or faster, on a loaded machine)."""
    cfg = _cfg()
    infer_s = 0.02
    invalid = lambda k: k % 3 == 0  # noqa: E731 - every third frame: a depth hole at the grasp centre
    pred = st.FixedPredictor([GRASP], [0], [0.9], sleep_s=infer_s)
    ex = st.AnswerAll("skipped")  # frees the target at once: every valid frame may release
    n = 90
    res = runner.run(
        st.TableSource(n, hole=invalid, hole_at=GRASP[:2]),
        pred,
        cfg,
        str(tmp_path),
        executors=[ex],
        rate_hz=2.0 / infer_s,
        progress=False,
    )
    s = res.summary
    dropped = sum(s["drops"].values())
    assert s["frames_read"] == n
    assert s["frames_processed"] + dropped + s["queued_at_end"] == n
    assert dropped > 0 and s["frames_processed"] < n
    assert s["queue"]["max"] <= cfg.schedule.queue_size
    assert res.packets, "valid frames must still release packets"
    assert not [p for p in res.packets if invalid(p.frame_id)]
    assert s["reasons"]["depth_invalid"] > 0
    assert s["feedback"]["skipped"] == len(res.packets) and s["executed"] == 0


@pytest.mark.xdist_group("predict")
def test_real_predictor_runs_through_the_stream(tmp_path):
    """The stand-in checkpoint's Predictor (JAX): every stage timed, detections as predict gives."""
    from jgrasp.export.predictor import Predictor
    from tests.helpers import export_standin, train_data

    data = train_data.write_dataset(str(tmp_path / "data"), size=64)
    config = export_standin.tiny_config(data, str(tmp_path / "run"), modules=False)
    export_standin.write_checkpoint(config)
    pred = Predictor.from_checkpoint(config.workdir)
    source = st.TableSource(3)
    res = runner.run(source, pred, _cfg(), str(tmp_path / "out"), progress=False)
    frame0 = st.TableSource(1).read(0.0)
    direct = pred.predict(frame0.rgb, frame0.depth, frame0.name)
    assert len(direct) > 0  # random weights: plenty of boxes above the score threshold
    assert res.frames[0]["detections"] == len(direct)
    assert res.summary["frames_processed"] == 3
    for key in ("pre_s", "infer_s", "post_s"):
        assert all(r[key] > 0 for r in res.frames), key


def test_packet_cap_sends_the_best_target_first_and_defers_the_rest(tmp_path):
    cfg = _cfg()
    cfg.stream.max_packets_per_frame = 1
    second = (20.0, 44.0, 6.0, 3.0, -1.0)
    pred = st.FixedPredictor([second, GRASP], [0, 1], [0.7, 0.9])
    res = runner.run(
        st.TableSource(5),
        pred,
        cfg,
        str(tmp_path),
        executors=[st.AnswerAll("skipped")],
        progress=False,
    )
    per_frame = [r["packets"] for r in res.frames]
    assert per_frame == [0, 0, 1, 1, 1]
    assert [p.track_id for p in res.packets] == [1, 1, 1]  # GRASP's track (score 0.9) every time
    assert res.summary["reasons"][runner.DEFERRED] == 3
