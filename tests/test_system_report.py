"""``make system-report``'s function on a stand-in checkpoint with every run a few frames long."""

from __future__ import annotations

import json
import os

import pytest

from data_pipeline.vocabulary import SCENARIOS
from jgrasp.system import config as system_config
from jgrasp.system import report
from tests.helpers import export_standin, train_data

pytestmark = pytest.mark.xdist_group("predict")


def test_report_writes_three_tables_overload_and_pictures(tmp_path):
    data = train_data.write_dataset(str(tmp_path / "data"), size=64)
    config = export_standin.tiny_config(data, str(tmp_path / "run"), modules=False)
    export_standin.write_checkpoint(config)
    config.system = system_config.get_config()
    r = config.system.report
    r.latency_frames, r.cycles, r.ablation_frames = 4, 3, 3
    r.replay_frames, r.overload_frames, r.invalid_every = 2, 40, 3
    out = str(tmp_path / "report")
    result = report.system_report_for_config(config, out=out)
    for name in ("report.md", "report.json", "latency_hist.png", "timeline.png"):
        assert os.path.getsize(os.path.join(out, name)) > 0, name
    with open(os.path.join(out, "report.json"), encoding="utf-8") as f:
        on_disk = json.load(f)
    assert on_disk["table6"] == result["table6"]
    assert list(result["table5_ms"]) == ["JAX-CPU"]  # nothing exported: no ONNX row
    assert set(result["table6"]) == set(SCENARIOS)
    assert [m["frames"] for m in result["table6"].values()] == [3] * 4
    assert set(result["table6_labels"]) == set(SCENARIOS)
    assert list(result["table7"]) == [name for name, _ in report.ABLATIONS]
    for stage, _ in report.STAGES:
        assert result["table5_ms"]["JAX-CPU"][stage]["p50"] > 0, stage
    o = result["overload"]
    assert o["frames"] == 40 and o["packets_from_dropped_depth"] == 0
    assert o["queue_max"] <= o["queue_size"]
    md = open(os.path.join(out, "report.md"), encoding="utf-8").read()
    assert "Table 5" in md and "Table 6" in md and "Table 7" in md and result["cpu"] in md
    assert all(s in md for s in SCENARIOS)
