"""``make system-report EXP=<name>``: the paper's Tables 5-7 on the closed-loop synthetic cell.

Every row is one run of :func:`jgrasp.system.runner.run` on a
:class:`~jgrasp.system.sources.SyntheticCell` of the experiment's ``config.scenes``
and ``config.seed``, as fast as possible (no camera rate), with the sizes of
``config.system.report`` (:mod:`jgrasp.system.config`); the number of frames and
the seed are written next to each table.

* Table 5, latency (ms; median, p95, p99) per stage and backend: pre-processing
  (letterbox + Eq. 1), inference (the backend's forward pass), decode + NMS,
  packaging (Eq. 15, the check, Eq. 16, publishing) and total (capture to
  packets out, queue wait included). JAX-CPU is the experiment's checkpoint,
  ONNX-Runtime-CPU its ``<workdir>/export/model.onnx`` when exported. Each
  backend is warmed up on one frame first (the JAX compile is not a latency).
* Table 6, per scenario (the generator's four): jitter ``σ_fb`` (standard
  deviation of the intervals between executor results, ms), cache hit rate (the
  runner's definition: detections updating an already confirmed track / all
  detections entering the buffer), call success rate (packets executed /
  released, Eq. 17's ``r_call``), task success rate (lifts / executions), the
  longest run of successful executions, and executions. The same scenes once
  more with the generator's own labels as the detections
  (:mod:`jgrasp.system.oracle`): the upper bound the loop, the check and the
  simulated gripper allow a perfect detector.
* Table 7, the same over the mixed scenario sequence with each module switched
  off in turn (``config.system.stream.use_buffer`` / ``use_check`` /
  ``use_feedback``) and Eq. 17's ``J_sys`` per row.
* Overload: cell frames replayed twice as fast as the layer processes them
  (2 / the median of pre-processing + inference + decode + packaging measured in
  Table 5's run of that backend)
  (every ``invalid_every``-th with its depth dropped out), for
  ``overload_frames`` frames: drops, queue bound, p99 total latency of frames
  that released packets, packets from dropped-out depth (must be 0).

Writes ``report.md``, ``report.json``, ``latency_hist.png`` (total latency per
backend) and ``timeline.png`` (queue length and latency over the overload run)
into ``out`` (default ``<workdir>/system_report``).
"""

from __future__ import annotations

import json
import os

import matplotlib
import ml_collections
import numpy as np
import tqdm

from data_pipeline.synth import fingerprint
from data_pipeline.vocabulary import SCENARIOS
from jgrasp.export import predict as predict_lib
from jgrasp.export.onnx_export import MODEL_FILE
from jgrasp.ops import cpu
from jgrasp.system import oracle as oracle_lib
from jgrasp.system import runner, sources
from jgrasp.system.stream import system_config_of

matplotlib.use("Agg")  # files only
import matplotlib.pyplot as plt  # noqa: E402  (after the headless backend is chosen)

STAGES = (
    ("pre_s", "pre-processing"),
    ("infer_s", "inference"),
    ("post_s", "decode + NMS"),
    ("packaging_s", "packaging"),
    ("total_s", "total"),
)
ABLATIONS = (
    ("full system", {}),
    ("no temporal buffer", {"use_buffer": False}),
    ("no consistency check", {"use_check": False}),
    ("no feedback", {"use_feedback": False}),
)


def _cell_cfg(cfg: ml_collections.ConfigDict, scenario: str, **stream) -> ml_collections.ConfigDict:
    c = sources.with_cell_cap(cfg)
    c.cell.scenario = scenario
    if int(cfg.report.first_scene) >= 0:
        c.cell.first_scene = int(cfg.report.first_scene)
    for k, v in stream.items():
        c.stream[k] = v
    return c


def _cell_run(config, cfg, predictor, out_dir: str, frames: int, oracle: bool = False):
    """One closed-loop run; ``oracle``: the generator's labels stand in for the detections."""
    if oracle:
        cfg = ml_collections.ConfigDict(cfg.to_dict())
        cfg.cell.truth = True
    cell = sources.SyntheticCell(config.scenes, fingerprint.root_seed(config), cfg.cell)
    source = oracle_lib.TruthTap(cell) if oracle else cell
    predictor = oracle_lib.OraclePredictor(source) if oracle else predictor
    return runner.run(
        source,
        predictor,
        cfg,
        out_dir,
        executors=[cell],
        max_frames=frames,
        drain_s=0.0,
        progress=False,
    )


def _warm_up(predictor, config, cfg) -> None:
    cell = sources.SyntheticCell(config.scenes, fingerprint.root_seed(config), cfg.cell)
    try:
        f = cell.read(0.0)
        predictor.predict(f.rgb, f.depth, f.name)
    finally:
        cell.close()


def loop_metrics(res: runner.RunResult) -> dict:
    """Table 6's columns (and Eq. 17) of one closed-loop run."""
    s = res.summary
    cell = s["executors"].get("SyntheticCell", {})
    times = [r["received_s"] for r in res.feedback if r["result"] != runner.SKIPPED]
    jitter = float(np.std(np.diff(times))) if len(times) >= 3 else None
    return {
        "frames": s["frames_processed"],
        "packets": s["packets"],
        "executed": s["executed"],
        "jitter_ms": None if jitter is None else 1e3 * jitter,
        "cache_hit_rate": s["cache_hit_rate"],
        "call_success_rate": s["executed"] / s["packets"] if s["packets"] else 0.0,
        "task_success_rate": cell.get("task_success_rate", 0.0),
        "longest_success_streak": cell.get("longest_success_streak", 0),
        "J_sys": None if s["cost"] is None else s["cost"]["J_sys"],
    }


def _fmt(v, pct=False, digits=1) -> str:
    if v is None:
        return "n/a"
    return (
        f"{100 * v:.{digits}f} %"
        if pct
        else (f"{v:.{digits}f}" if isinstance(v, float) else str(v))
    )


def _table_row(cells) -> str:
    return "| " + " | ".join(map(str, cells)) + " |"


def _loop_table(rows: dict[str, dict], first: str, cost: bool) -> list[str]:
    """Tables 6 and 7: a row per scenario or variant; ``cost`` adds the J_sys column."""
    titles = [first, "frames", "packets", "executed", "jitter σ_fb (ms)", "cache hit rate"]
    titles += ["call success", "task success", "longest streak"] + (["J_sys"] if cost else [])
    lines = [_table_row(titles), "|" + "---|" * len(titles)]
    for name, m in rows.items():
        cells = [name, m["frames"], m["packets"], m["executed"], _fmt(m["jitter_ms"])]
        cells += [_fmt(m[k], True) for k in ("cache_hit_rate", "call_success_rate")]
        cells += [_fmt(m["task_success_rate"], True), m["longest_success_streak"]]
        cells += [_fmt(m["J_sys"], digits=3)] if cost else []
        lines.append(_table_row(cells))
    return lines


def _plots(
    out: str, latency_runs: dict[str, runner.RunResult], overload: runner.RunResult | None
) -> list[str]:
    written = []
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for name, res in latency_runs.items():
        ax.hist([1e3 * r["total_s"] for r in res.frames], bins=30, alpha=0.6, label=name)
    ax.set_xlabel("total latency per frame (ms)")
    ax.set_ylabel("frames")
    ax.legend()
    fig.tight_layout()
    path = os.path.join(out, "latency_hist.png")
    fig.savefig(path, dpi=120)
    plt.close(fig)
    written.append(path)
    if overload is not None and overload.frames:
        t = [r["t_s"] for r in overload.frames]
        fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 4.5), sharex=True)
        a1.plot(t, [r["queue"] for r in overload.frames], lw=0.8)
        a1.set_ylabel("queue length")
        a2.plot(t, [1e3 * r["total_s"] for r in overload.frames], lw=0.8)
        a2.set_ylabel("total latency (ms)")
        a2.set_xlabel("time (s)")
        fig.tight_layout()
        path = os.path.join(out, "timeline.png")
        fig.savefig(path, dpi=120)
        plt.close(fig)
        written.append(path)
    return written


def system_report_for_config(
    config: ml_collections.ConfigDict,
    *,
    ckpt: str | None = None,
    onnx_path: str | None = None,
    out: str | None = None,
) -> dict:
    """Measures and writes Tables 5-7 and the overload run (module docstring); returns the JSON."""
    cfg = system_config_of(config)
    rep = cfg.report
    out = out or os.path.join(config.workdir, "system_report")
    os.makedirs(out, exist_ok=True)
    backends = {"JAX-CPU": predict_lib.make_predictor(config, ckpt, None)}
    onnx_path = onnx_path or os.path.join(config.workdir, "export", MODEL_FILE)
    if os.path.isfile(onnx_path):
        backends["ONNX-Runtime-CPU"] = predict_lib.make_predictor(config, None, onnx_path)
    primary_name = "ONNX-Runtime-CPU" if "ONNX-Runtime-CPU" in backends else "JAX-CPU"
    primary = backends[primary_name]
    seed = fingerprint.root_seed(config)
    first = sources.first_scene(config.scenes, _cell_cfg(cfg, "").cell)
    n_runs = len(backends) + 2 * len(SCENARIOS) + len(ABLATIONS) + 1
    bar = tqdm.tqdm(total=n_runs, desc="system report", unit="run")
    latency_runs, t5, t6, t6_labels, t7 = {}, {}, {}, {}, {}
    for name, predictor in backends.items():
        c = _cell_cfg(cfg, "")
        _warm_up(predictor, config, c)
        res = _cell_run(
            config,
            c,
            predictor,
            os.path.join(out, "runs", f"latency-{name}"),
            int(rep.latency_frames),
        )
        latency_runs[name] = res
        t5[name] = {
            k: {
                q: 1e3 * res.summary["latency_s"][k].get(q, float("nan"))
                for q in ("p50", "p95", "p99")
            }
            for k, _ in STAGES
        }
        bar.update(1)
    for scenario in SCENARIOS:
        res = _cell_run(
            config,
            _cell_cfg(cfg, scenario),
            primary,
            os.path.join(out, "runs", f"scenario-{scenario}"),
            int(rep.cycles),
        )
        t6[scenario] = loop_metrics(res)
        bar.update(1)
        res = _cell_run(
            config,
            _cell_cfg(cfg, scenario),
            None,
            os.path.join(out, "runs", f"labels-{scenario}"),
            int(rep.cycles),
            oracle=True,
        )
        t6_labels[scenario] = loop_metrics(res)
        bar.update(1)
    for name, switches in ABLATIONS:
        res = _cell_run(
            config,
            _cell_cfg(cfg, "", **switches),
            primary,
            os.path.join(out, "runs", "ablation-" + name.replace(" ", "-")),
            int(rep.ablation_frames),
        )
        t7[name] = loop_metrics(res)
        bar.update(1)
    overload = _overload(config, cfg, primary, latency_runs[primary_name], out)
    bar.update(1)
    bar.close()
    result = {
        "experiment": config.get("name", ""),
        "seed": seed,
        "first_scene": first,
        "cpu": cpu.model_name(),
        "primary_backend": primary_name,
        "table5_ms": t5,
        "table6": t6,
        "table6_labels": t6_labels,
        "table7": t7,
        "overload": overload["summary"],
        "latency_frames": int(rep.latency_frames),
        "cycles": int(rep.cycles),
        "ablation_frames": int(rep.ablation_frames),
    }
    with open(os.path.join(out, "report.json"), "w", encoding="utf-8") as f:
        json.dump(result, f, indent=2)
    pngs = _plots(out, latency_runs, overload["result"])
    md = _markdown(result, cfg)
    with open(os.path.join(out, "report.md"), "w", encoding="utf-8") as f:
        f.write(md)
    print(md)
    print(
        f"written: {os.path.join(out, 'report.md')}, report.json, "
        + ", ".join(os.path.basename(p) for p in pngs)
    )
    return result


def _overload(config, cfg, predictor, latency_run: runner.RunResult, out: str) -> dict:
    rep = cfg.report
    c = _cell_cfg(cfg, "")
    cell = sources.SyntheticCell(config.scenes, fingerprint.root_seed(config), c.cell)
    try:
        frames = [cell.read(0.0) for _ in range(int(rep.replay_frames))]
    finally:
        cell.close()
    # The layer's own time per frame (the predictor and packaging), measured in the latency run.
    model_s = np.median(
        [r["pre_s"] + r["infer_s"] + r["post_s"] + r["packaging_s"] for r in latency_run.frames]
    )
    rate = 2.0 / max(float(model_s), 1e-4)
    every = int(rep.invalid_every)
    res = runner.run(
        sources.ReplaySource(frames, invalid_every=every),
        predictor,
        c,
        os.path.join(out, "runs", "overload"),
        rate_hz=rate,
        max_frames=int(rep.overload_frames),
        progress=False,
    )
    s = res.summary
    released = [r["total_s"] for r in res.frames if r["packets"]]
    bad = [p for p in res.packets if every and p.frame_id % every == 0]
    return {
        "result": res,
        "summary": {
            "frames": s["frames_read"],
            "processed": s["frames_processed"],
            "rate_hz": rate,
            "processing_median_ms": 1e3 * float(model_s),
            "drops": s["drops"],
            "queue_max": s["queue"]["max"],
            "queue_size": s["queue"]["size"],
            "packets": s["packets"],
            "p99_total_ms_released": 1e3 * float(np.percentile(released, 99)) if released else None,
            "p99_total_ms_all": 1e3 * s["latency_s"]["total_s"].get("p99", float("nan")),
            "packets_from_dropped_depth": len(bad),
            "depth_invalid": s["reasons"]["depth_invalid"],
            "invalid_every": every,
        },
    }


def _markdown(r: dict, cfg) -> str:
    lines = [
        f"# System report: {r['experiment']}",
        "",
        f"CPU: {r['cpu']}; seed {r['seed']}, cell scenes from index {r['first_scene']}; "
        f"Tables 6-7 and the overload run use {r['primary_backend']}.",
        "",
        f"## Table 5: latency (ms), {r['latency_frames']} frames per backend, mixed scenarios",
        "",
        "| backend | " + " | ".join(f"{label} p50 / p95 / p99" for _, label in STAGES) + " |",
        "|---|" + "---|" * len(STAGES),
    ]
    for name, row in r["table5_ms"].items():
        lines.append(
            f"| {name} | "
            + " | ".join(
                f"{row[k]['p50']:.1f} / {row[k]['p95']:.1f} / {row[k]['p99']:.1f}"
                for k, _ in STAGES
            )
            + " |"
        )
    lines += ["", f"## Table 6: closed loop per scenario, {r['cycles']} frames each", ""]
    lines += _loop_table(r["table6"], "scenario", cost=False)
    lines += [
        "",
        f"Table 6, labels: the same scenes with the generator's labels as detections (perception "
        f"upper bound: what the loop, the check and the gripper allow), {r['cycles']} frames each",
        "",
    ]
    lines += _loop_table(r["table6_labels"], "scenario", cost=False)
    lines += [
        "",
        f"## Table 7: module ablation, {r['ablation_frames']} frames each, mixed scenarios",
        "",
    ]
    lines += _loop_table(r["table7"], "variant", cost=True)
    o = r["overload"]
    lines += [
        "",
        "## Overload",
        "",
        f"{o['frames']} frames at {o['rate_hz']:.1f} Hz "
        f"(2 / the median processing time {o['processing_median_ms']:.1f} ms), "
        f"every {o['invalid_every']}th with its depth dropped out: {o['processed']} processed, "
        f"dropped {o['drops']}, queue max {o['queue_max']} of {o['queue_size']}, "
        f"{o['packets']} packets ({o['packets_from_dropped_depth']} from dropped-out depth), "
        f"p99 total latency {_fmt(o['p99_total_ms_released'])} ms "
        "for frames that released packets, "
        f"{_fmt(o['p99_total_ms_all'])} ms over all processed frames.",
        "",
    ]
    w = cfg.cost
    lines += [
        f"J_sys weights {tuple(w.weights)}, latency reference {w.latency_ref_s} s, "
        f"jitter reference {w.jitter_ref_s} s (jgrasp.system.cost).",
        "",
    ]
    return "\n".join(lines)
