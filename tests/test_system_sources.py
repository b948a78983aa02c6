"""Stream sources: a folder of RGB-D frames with its camera file; the closed-loop synthetic cell."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from data_pipeline.synth import config as synth_config
from jgrasp.system import config as system_config
from jgrasp.system import runner, sources
from tests.helpers import system_standin as st


def _write_folder(folder, n=3, camera=True):
    folder.mkdir(exist_ok=True)
    rng = np.random.default_rng(0)
    for k in range(n):
        rgb = rng.integers(0, 255, (st.SIZE, st.SIZE, 3), dtype=np.uint8)
        cv2.imwrite(str(folder / f"f{k:03d}.png"), rgb[..., ::-1])
        depth_mm = np.full((st.SIZE, st.SIZE), 600 + k, np.uint16)
        depth_mm[:3, :3] = 0
        cv2.imwrite(str(folder / f"f{k:03d}_depth.png"), depth_mm)
    if camera:
        K, T = st.camera()
        (folder / "camera.json").write_text(
            json.dumps({"K": K.tolist(), "T_base_cam": T.tolist(), "source_id": "left"})
        )
    return folder


def test_folder_source_reads_frames_camera_and_metres(tmp_path):
    folder = _write_folder(tmp_path / "frames")
    src = sources.FolderSource(str(folder))
    K, T = st.camera()
    frames = [src.read(float(k)) for k in range(3)]
    assert src.read(3.0) is None
    assert [f.frame_id for f in frames] == [0, 1, 2] and [f.timestamp for f in frames] == [
        0.0,
        1.0,
        2.0,
    ]
    for k, f in enumerate(frames):
        np.testing.assert_array_equal(f.K, K)
        np.testing.assert_array_equal(f.T_base_cam, T)
        assert f.source_id == "left" and f.name.endswith(f"f{k:03d}.png")
        assert f.depth[10, 10] == pytest.approx((600 + k) / 1000.0) and f.depth[0, 0] == 0.0
        assert f.rgb.shape == (st.SIZE, st.SIZE, 3) and f.rgb.dtype == np.uint8


def test_folder_source_loops_and_runs_through_the_runner(tmp_path):
    folder = _write_folder(tmp_path / "frames", n=2)
    src = sources.FolderSource(str(folder), loop=True)
    pred = st.FixedPredictor([(40.0, 24.0, 8.0, 4.0, 0.3)], [0], [0.9])
    res = runner.run(
        src, pred, system_config.get_config(), str(tmp_path / "out"), max_frames=5, progress=False
    )
    assert res.summary["frames_read"] == res.summary["frames_processed"] == 5
    assert len(res.packets) == 1  # looped frames are new frames of the same target: one packet
    assert res.packets[0].position[2] == pytest.approx(st.HEIGHT_M - 0.600, abs=2e-3)


def test_folder_source_errors_name_the_problem(tmp_path):
    with pytest.raises(FileNotFoundError, match="camera.json"):
        sources.FolderSource(str(_write_folder(tmp_path / "nocam", camera=False)))
    bad = _write_folder(tmp_path / "badcam")
    (bad / "camera.json").write_text(
        json.dumps({"K": np.eye(3).tolist(), "T_base_cam": (2 * np.eye(4)).tolist()})
    )
    with pytest.raises(ValueError, match="rigid"):
        sources.FolderSource(str(bad))
    nodepth = _write_folder(tmp_path / "nodepth", n=1)
    (nodepth / "f000_depth.png").unlink()
    src = sources.FolderSource(str(nodepth))
    with pytest.raises(FileNotFoundError, match="f000.png: no depth"):
        src.read(0.0)
    with pytest.raises(FileNotFoundError, match="no such folder"):
        sources.FolderSource(str(tmp_path / "missing"))


def test_synthetic_cell_truth_labels_with_the_configured_closing_step(monkeypatch):
    """The cell's oracle labels its frames as the generator labels scenes, the near-minimum
    closings of ``config.scenes.closing_step_deg`` included."""
    from data_pipeline.synth import labels as labels_lib

    seen, real = [], labels_lib.geometric_grasps

    def spy(*args, **kwargs):
        seen.append(kwargs.get("closing_step_deg"))
        return real(*args, **kwargs)

    monkeypatch.setattr(labels_lib, "geometric_grasps", spy)
    scenes = synth_config.preset("tiny")
    scenes.closing_step_deg = 15.0
    cfg = system_config.get_config()
    cfg.cell.truth = True
    cfg.cell.max_scenes = 1
    frame = sources.SyntheticCell(scenes, seed=0, cell_cfg=cfg.cell).read(0.0)
    assert frame is not None and seen == [15.0]


def test_synthetic_cell_closed_loop_lifts_parts_and_feeds_back(tmp_path):
    """One tiny part_sorting scene, perfect perception: packets are executed in the simulated cell,
    lifted parts disappear from the next frames, the results come back as feedback."""
    scenes = synth_config.preset("tiny")
    cfg = system_config.get_config()
    cfg.cell.truth = True
    cfg.cell.scenario = "part_sorting"
    cfg.cell.max_scenes = 1
    cfg.cell.camera_jitter_m = 0.0005
    cell = sources.SyntheticCell(scenes, seed=0, cell_cfg=cfg.cell)
    parts0 = len(cell.bodies)
    tap = st.TruthTap(cell)
    res = runner.run(
        tap,
        st.OraclePredictor(tap),
        cfg,
        str(tmp_path),
        executors=[cell],
        max_frames=14,
        progress=False,
    )
    s = res.summary
    log = cell.log
    assert s["executed"] == len(log) >= 2
    lifted = sum(r["result"] == "success" for r in log)
    assert lifted >= 1, log
    assert s["feedback"]["success"] == lifted
    assert s["executors"]["SyntheticCell"]["executed"] == len(log)
    # Every frame shows the parts left after the lifts of the frames before it.
    lifts = [r["frame_id"] for r in res.feedback if r["result"] == "success"]
    assert [f["parts"] for f in tap.frames] == [
        parts0 - sum(k < f["frame_id"] for k in lifts) for f in tap.frames
    ]
    if lifted == parts0:  # a cleared scene ends a one-scene cell
        assert s["executors"]["SyntheticCell"]["scenes_cleared"] == 1 and s["frames_read"] < 14
    # Executed packets were released by the check (after min_hits frames), at most one per
    # executed frame.
    assert min(p.frame_id for p in res.packets) >= cfg.check.min_hits - 1
    assert cell.client is None  # the runner closed the source
