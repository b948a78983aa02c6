"""``jgrasp stream``: an experiment's predictor on a live source through the online layer.

``--source synthetic`` runs the closed-loop cell (:class:`jgrasp.system.sources.SyntheticCell`,
the experiment's ``config.scenes`` and ``config.seed``); a ROS bag (a rosbag2 folder with
``metadata.yaml``, an ``.mcap`` or a ``.bag`` file) is read by :class:`jgrasp.system.bag.BagSource`;
any other folder is a folder of RGB-D frames with its ``camera.json``
(:class:`jgrasp.system.sources.FolderSource`).
Packets also go out over ZeroMQ when ``config.system.stream.zmq_pub`` is set.
The online layer's settings are ``config.system`` when the experiment has that
section, else :func:`jgrasp.system.config.get_config`. Writes the run's logs into
``out`` (default ``<workdir>/stream/<source name>``) and prints where they are.
"""

from __future__ import annotations

import os

import ml_collections

from data_pipeline.synth import fingerprint
from jgrasp.core.errors import UserError
from jgrasp.export import predict as predict_lib
from jgrasp.system import bag, runner, sources
from jgrasp.system import config as system_config
from jgrasp.system.transport import ZmqTransport


def system_config_of(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """The experiment's ``config.system``, or the defaults."""
    return config.system if "system" in config else system_config.get_config()


def make_source(
    config: ml_collections.ConfigDict, source: str, system_cfg: ml_collections.ConfigDict
):
    """``(source, executors it brings)`` for ``--source``."""
    if source == "synthetic":
        cell = sources.SyntheticCell(config.scenes, fingerprint.root_seed(config), system_cfg.cell)
        return cell, [cell]
    is_bag = os.path.isfile(os.path.join(source, "metadata.yaml")) or (
        os.path.isfile(source) and source.endswith((".mcap", ".bag"))
    )
    if is_bag:
        return bag.BagSource(source), []
    if not os.path.isdir(source):
        raise UserError(
            f"--source {source}: neither 'synthetic', a ROS bag, nor a folder of RGB-D frames"
        )
    return sources.FolderSource(source), []


def stream_for_config(
    config: ml_collections.ConfigDict,
    *,
    source: str = "synthetic",
    ckpt: str | None = None,
    onnx_path: str | None = None,
    out: str | None = None,
    rate_hz: float | None = None,
    max_frames: int | None = None,
    threads: int = 0,
) -> runner.RunResult:
    """Runs the stream (module docstring).

    ``rate_hz`` / ``max_frames``, when given, override those of ``config.system.stream``.
    """
    cfg = system_config_of(config)
    if source == "synthetic":
        cfg = sources.with_cell_cap(cfg)
    src, executors = make_source(
        config, source, cfg
    )  # first: a wrong --source fails before any model loads
    try:
        predictor = predict_lib.make_predictor(config, ckpt, onnx_path, threads)
    except BaseException:
        src.close()
        raise
    transport = None
    if cfg.stream.zmq_pub:
        transport = ZmqTransport(cfg.stream.zmq_pub, cfg.stream.zmq_feedback)
        executors = [*executors, transport]
        print(
            f"packets on {transport.pub_endpoint}"
            + (
                f", feedback on {transport.feedback_endpoint}"
                if transport.feedback_endpoint
                else ""
            )
        )
    name = "synthetic" if source == "synthetic" else os.path.basename(os.path.normpath(source))
    out = out or os.path.join(config.workdir, "stream", name)
    frames = int(cfg.stream.max_frames if max_frames is None else max_frames)
    try:
        res = runner.run(
            src,
            predictor,
            cfg,
            out,
            executors=executors,
            rate_hz=float(cfg.stream.rate_hz if rate_hz is None else rate_hz),
            max_frames=frames or None,
            drain_s=float(cfg.stream.drain_s),
        )
    finally:
        if transport is not None:
            transport.close()
    print_summary(res, f"{predictor.backend.name} ({predictor.name})")
    return res


def print_summary(res: runner.RunResult, what: str) -> None:
    """A few lines: frames, drops, packets, rejections, latency, task success, Eq. 17."""
    s = res.summary
    lat = s["latency_s"]["total_s"]
    print(
        f"{what}: {s['frames_processed']} of {s['frames_read']} frames in {s['wall_s']:.1f} s "
        f"({s['fps']:.1f} fps), dropped {s['drops']}"
    )
    if lat.get("n"):
        print(
            f" latency total p50 {1e3 * lat['p50']:.1f} ms, p99 {1e3 * lat['p99']:.1f} ms; "
            f"queue max {s['queue']['max']} of {s['queue']['size']}"
        )
    shown = {k: v for k, v in s["reasons"].items() if v and k != "released"}
    print(f" packets {s['packets']}; not released: {shown}")
    for name, st in s.get("executors", {}).items():
        if "task_success_rate" in st:
            success = 100 * st["task_success_rate"]
            print(
                f" {name}: {st['executed']} executed, task success {success:.0f} %, "
                f"by result {st['by_result']}"
            )
    if s.get("cost"):
        print(f" J_sys (Eq. 17) {s['cost']['J_sys']:.3f}")
    print(f" logs: {res.out_dir}/{{packets,rejections,feedback,frames}}.jsonl, stats.json")
