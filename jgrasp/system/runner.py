"""Stream runner: frames -> Eq. 14 -> predictor -> Eq. 15 -> check -> Eq. 16 -> executors, and back.

One tick of :func:`run`::

    source.read(t) ─► schedule.push (bounded queue)
        ─► schedule.select (Eq. 14; stale/superseded dropped)
        ─► predictor (pre-processing, inference, decode + NMS) ─► buffer.update (Eq. 15, live ξ)
        ─► check.check_track per track (live score threshold) ─► packet.make_packet (Eq. 16)
        ─► every executor's ``publish`` ─► every executor's ``poll_feedback`` ─► feedback.apply

Arrivals. With ``rate_hz > 0`` the camera fires at that rate on the runner's
clock: frame ``k`` is captured at ``t0 + k / rate_hz`` and every frame due by
the start of a tick is read and queued, so frames arriving faster than
inference pile into the bounded queue and are dropped there (overflow, stale,
superseded: :mod:`jgrasp.system.schedule`), never held in memory. A frame's
timestamp is its scheduled capture time, so time spent waiting counts in its
age and in the total latency. With ``rate_hz = 0`` (as fast as possible) one
frame is read per tick and stamped when ``read`` returns: what a source spends
making a frame (rendering, decoding a file) is not latency of the layer.

Latencies per processed frame (s): ``pre_s``, ``infer_s``, ``post_s`` (the
predictor's three stages), ``packaging_s`` (Eq. 15, the check, Eq. 16),
``total_s`` (capture to packets ready, queue wait included) and ``publish_s``
(handing the packets to the executors; for the synthetic cell that includes
executing them in simulation, so it is kept out of ``total_s``).

One packet per target. A released track is *in flight* until an executor's
feedback names it; meanwhile the check's release is held back (counted as
``awaiting_feedback``), so a robot gets one packet per target, not one per
frame. Without an executor that answers, every target is released once.
``stream.max_packets_per_frame`` (0 = no limit) caps the packets of one frame,
best presence score first; the others wait (counted as ``deferred``) for a
later frame, so an executor that takes one grasp at a time is not handed
packets it must skip.

Executors are objects with ``publish(packets, frame)`` and
``poll_feedback() -> list[dict]``; a feedback dict is
``{"track_id", "frame_id", "source_id", "result"}`` with ``result`` one of
:data:`jgrasp.system.feedback.RESULTS` or ``"skipped"`` (received, not
executed: frees the target, changes no threshold, counts as not called in
Eq. 17).

The predictor is any object with ``predict(rgb, depth, name)``
(:class:`jgrasp.export.predictor.Predictor`, or a stand-in); when it also has
``preprocess`` / ``infer`` / ``postprocess`` (the Predictor does) the three are
timed separately. Its result is either the Predictor's detections (with
``to_json()``) or a :class:`jgrasp.system.detections.Detections`.

Module switches (``config.system.stream``, for Table 7's ablation):
``use_buffer = False`` makes Eq. 15 memoryless (λ = 0, a track is born
confirmed and dies at its first miss, ``min_hits = 1``: each frame's detections
stand alone, associated only for their ids); ``use_check = False`` releases
every track matched in this frame whose centre has a depth reading (the one
thing a packet cannot be made without), skipping the other rules;
``use_feedback = False`` logs executor results but changes no threshold.

Cache hits. The temporal buffer is the layer's cache of targets; a detection
entering it (above ξ) is a *hit* when it updates a track that was already
confirmed before this frame, a miss when it starts or feeds a tentative one.
The run's cache hit rate is hits / detections entering the buffer.

Outputs in ``out_dir``: ``packets.jsonl`` (every packet, the JSON of
:mod:`jgrasp.system.packet` plus ``source_id``), ``rejections.jsonl`` (every
track not released, with its reason, per frame), ``feedback.jsonl`` (every
executor result and what it changed), ``frames.jsonl`` (per processed frame:
queue length, latencies in s; per dropped frame its reason) and
``stats.json`` (:func:`summarise`, with Eq. 17 from :mod:`jgrasp.system.cost`).
"""

from __future__ import annotations

import dataclasses
import gc
import json
import os
import time
from collections.abc import Callable, Sequence

import ml_collections
import numpy as np
import tqdm

from data_pipeline.vocabulary import PART_CLASSES
from jgrasp.system import buffer as buffer_lib
from jgrasp.system import check as check_lib
from jgrasp.system import cost as cost_lib
from jgrasp.system import detections as det_lib
from jgrasp.system import feedback as feedback_lib
from jgrasp.system import packet as packet_lib
from jgrasp.system import schedule as schedule_lib
from jgrasp.system.frames import SensorFrame, check_frame

SKIPPED = "skipped"
AWAITING_FEEDBACK = "awaiting_feedback"
DEFERRED = "deferred"
BAD_FRAME = "bad_frame"
LATENCY_KEYS = ("pre_s", "infer_s", "post_s", "packaging_s", "total_s", "publish_s")


class FeedbackError(ValueError):
    """An executor's feedback message that does not follow the runner's format."""


def parse_feedback(d, where: str = "feedback") -> dict:
    """Checks one feedback dict (module docstring); returns it with plain types."""
    if not isinstance(d, dict):
        raise FeedbackError(f"{where}: expected a JSON object, got {type(d).__name__}")
    missing = [k for k in ("track_id", "frame_id", "source_id", "result") if k not in d]
    if missing:
        raise FeedbackError(f"{where}: missing fields {missing} in {d}")
    if d["result"] not in (*feedback_lib.RESULTS, SKIPPED):
        raise FeedbackError(
            f"{where}: result {d['result']!r} is not one of {(*feedback_lib.RESULTS, SKIPPED)}"
        )
    return {
        **d,
        "track_id": int(d["track_id"]),
        "frame_id": int(d["frame_id"]),
        "source_id": str(d["source_id"]),
        "result": str(d["result"]),
    }


@dataclasses.dataclass
class RunResult:
    """What a run leaves in memory: the summary (as in ``stats.json``), the per-frame records
    (as in ``frames.jsonl``), the packets and the feedback records, and the output folder."""

    summary: dict
    frames: list[dict]
    packets: list[packet_lib.TaskPacket]
    feedback: list[dict]
    out_dir: str


def ablated(system_cfg: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """``system_cfg`` with the modules ``system_cfg.stream`` switches off replaced (module doc)."""
    cfg = ml_collections.ConfigDict(system_cfg.to_dict())
    if not cfg.stream.get("use_buffer", True):
        cfg.buffer.retention = 0.0
        cfg.buffer.birth_hits = 1
        cfg.buffer.death_misses = 1
        cfg.check.min_hits = 1
    return cfg


def _release_unchecked(
    track: buffer_lib.Track, frame: SensorFrame, patch: int
) -> check_lib.Verdict:
    """The consistency check switched off: only what a packet cannot be made without."""
    if track.detection is None:
        return check_lib.Verdict(check_lib.Reason.NOT_SEEN_THIS_FRAME)
    try:
        grasp = packet_lib.to_base(track.box, frame.depth, frame.K, frame.T_base_cam, patch=patch)
    except ValueError:
        return check_lib.Verdict(check_lib.Reason.DEPTH_INVALID)
    if not (np.isfinite(grasp.position).all() and grasp.opening > 0):
        return check_lib.Verdict(check_lib.Reason.DEPTH_INVALID)
    return check_lib.Verdict(check_lib.Reason.RELEASED, grasp)


def _timed_predict(predictor, frame: SensorFrame, clock):
    """-> (system Detections, class names, pre s, infer s, post s)."""
    name = frame.name or f"{frame.source_id} frame {frame.frame_id}"
    if all(hasattr(predictor, a) for a in ("preprocess", "infer", "postprocess")):
        t0 = clock()
        image, letterbox = predictor.preprocess(frame.rgb, frame.depth, name)
        t1 = clock()
        raw = predictor.infer(image[None])
        t2 = clock()
        out = predictor.postprocess(raw, letterbox[None])[0]
        t3 = clock()
        times = (t1 - t0, t2 - t1, t3 - t2)
    else:
        t0 = clock()
        out = predictor.predict(frame.rgb, frame.depth, name)
        times = (0.0, clock() - t0, 0.0)
    names = tuple(getattr(out, "class_names", ()) or PART_CLASSES)
    dets = det_lib.from_dicts(out.to_json(), name) if hasattr(out, "to_json") else out
    return dets, names, *times


def _percentiles(values) -> dict:
    v = np.asarray(values, np.float64)
    if not v.size:
        return {"n": 0}
    return {
        "n": int(v.size),
        "mean": float(v.mean()),
        "p50": float(np.percentile(v, 50)),
        "p95": float(np.percentile(v, 95)),
        "p99": float(np.percentile(v, 99)),
        "max": float(v.max()),
    }


class _Logs:
    """The run's JSONL files (a line per record), line-buffered: a killed run keeps its logs."""

    def __init__(self, out_dir: str):
        os.makedirs(out_dir, exist_ok=True)
        self.files = {
            k: open(os.path.join(out_dir, f"{k}.jsonl"), "w", encoding="utf-8", buffering=1)  # noqa: SIM115
            for k in ("packets", "rejections", "feedback", "frames")
        }

    def write(self, kind: str, record: dict) -> None:
        self.files[kind].write(json.dumps(record, sort_keys=True) + "\n")

    def close(self) -> None:
        for f in self.files.values():
            f.close()


def run(
    source,
    predictor,
    system_cfg: ml_collections.ConfigDict,
    out_dir: str,
    *,
    executors: Sequence = (),
    rate_hz: float = 0.0,
    max_frames: int | None = None,
    drain_s: float = 0.0,
    progress: bool = True,
    clock: Callable[[], float] = time.perf_counter,
    sleep: Callable[[float], None] = time.sleep,
) -> RunResult:
    """Runs ``source`` through the online layer until it ends or ``max_frames`` frames were read.

    ``system_cfg``: ``config.system`` (:mod:`jgrasp.system.config`); ``rate_hz``:
    camera rate (0 = as fast as possible); ``drain_s``: after the last frame, how
    long to keep polling the executors for feedback on packets still in flight.
    Closes ``source``; the executors stay open (their owner closes them).
    """
    cfg = ablated(system_cfg)
    use_check = bool(cfg.stream.get("use_check", True))
    use_feedback = bool(cfg.stream.get("use_feedback", True))
    logs = _Logs(out_dir)
    queue = schedule_lib.QueueState()
    fb = feedback_lib.initial_state(cfg)
    tracks: dict[str, buffer_lib.Tracks] = {}
    in_flight: dict[tuple[str, int], int] = {}
    reasons: dict[str, int] = check_lib.tally({AWAITING_FEEDBACK: 0, DEFERRED: 0}, [])
    drops = {BAD_FRAME: 0}
    records: list[dict] = []
    packets: list[packet_lib.TaskPacket] = []
    feedback_records: list[dict] = []
    feedback_times: list[float] = []
    queue_lengths: list[int] = []
    read = 0
    exhausted = False
    period = 1.0 / rate_hz if rate_hz > 0 else 0.0
    t0 = clock()
    next_arrival = t0
    bar = tqdm.tqdm(
        total=max_frames, desc="stream", unit="frame", disable=not progress, dynamic_ncols=True
    )
    last_postfix = t0

    def reject(frame: SensorFrame, track: buffer_lib.Track, reason: str) -> None:
        reasons[reason] += 1
        logs.write(
            "rejections",
            {
                "frame_id": frame.frame_id,
                "source_id": frame.source_id,
                "track_id": track.track_id,
                "reason": reason,
                "score": round(track.score, 4),
                "hits": track.hits,
            },
        )

    def poll(now: float) -> None:
        nonlocal fb
        for ex in executors:
            for raw in ex.poll_feedback():
                msg = parse_feedback(raw, type(ex).__name__)
                key = (msg["source_id"], msg["track_id"])
                in_flight.pop(key, None)
                changed = {}
                if msg["result"] != SKIPPED:
                    if use_feedback:
                        fb, changed = feedback_lib.apply(
                            cfg.feedback, fb, msg["result"], msg["source_id"]
                        )
                    feedback_times.append(now)
                rec = {
                    **msg,
                    "received_s": now - t0,
                    "changed": {k: list(v) for k, v in changed.items()},
                }
                feedback_records.append(rec)
                logs.write("feedback", rec)

    def ingest(now: float) -> None:
        nonlocal queue, read, exhausted, next_arrival
        while not exhausted and (max_frames is None or read < max_frames):
            if period and now < next_arrival:
                return
            stamp = next_arrival if period else now
            frame = source.read(stamp)
            if frame is None:
                exhausted = True
                return
            if not period:
                frame = dataclasses.replace(frame, timestamp=clock())
            read += 1
            next_arrival += period
            try:
                check_frame(frame)
            except ValueError as e:
                drops[BAD_FRAME] += 1
                logs.write(
                    "frames",
                    {
                        "frame_id": frame.frame_id,
                        "source_id": frame.source_id,
                        "dropped": BAD_FRAME,
                        "error": str(e),
                    },
                )
                continue
            queue = schedule_lib.push(
                queue,
                schedule_lib.Frame(
                    frame_id=frame.frame_id,
                    timestamp=frame.timestamp,
                    source=frame.source_id,
                    data=frame,
                ),
                cfg.schedule,
            )
            if not period:
                return
        if max_frames is not None and read >= max_frames:
            exhausted = True

    # Objects made before the run (JAX, ONNX Runtime, the scene) are many and live on: frozen, the
    # cyclic collector stops rescanning them, whose full passes stalled ticks by 100-300 ms.
    gc.freeze()
    try:
        while True:
            now = clock()
            ingest(now)
            queue_lengths.append(len(queue.frames))
            queue, picked = schedule_lib.select(queue, clock(), cfg.schedule, fb.priority_boost)
            if picked is None:
                poll(clock())
                if exhausted:
                    break
                if period:
                    sleep(max(next_arrival - clock(), 0.0))
                continue
            frame: SensorFrame = picked.data
            src = frame.source_id
            dets, names, t_pre, t_inf, t_post = _timed_predict(predictor, frame, clock)
            t1 = clock()
            before = tracks.get(src, buffer_lib.Tracks())
            was_confirmed = {t.track_id for t in before.tracks if t.confirmed}
            state = buffer_lib.update(
                before, dets, frame.frame_id, cfg.buffer, retention_threshold=fb.retention_threshold
            )
            tracks[src] = state
            entered = len(dets) - (state.counts["gated"] - before.counts["gated"])
            hits = sum(
                t.detection is not None
                and t.frame_id == frame.frame_id
                and t.track_id in was_confirmed
                for t in state.tracks
            )
            queue = schedule_lib.report_confidence(queue, src, buffer_lib.confidence(state))
            ready = []
            for track in state.tracks:
                verdict = (
                    check_lib.check_track(
                        track,
                        frame.depth,
                        frame.K,
                        frame.T_base_cam,
                        cfg.check,
                        min_score=fb.score_threshold,
                    )
                    if use_check
                    else _release_unchecked(track, frame, cfg.check.depth_patch)
                )
                reason = verdict.reason.value
                if (
                    verdict.reason is check_lib.Reason.RELEASED
                    and (src, track.track_id) in in_flight
                ):
                    reason = AWAITING_FEEDBACK
                if reason == check_lib.Reason.RELEASED.value:
                    ready.append((track, verdict.grasp))
                else:
                    reject(frame, track, reason)
            ready.sort(key=lambda tg: (-tg[0].score, tg[0].track_id))
            cap = int(cfg.stream.get("max_packets_per_frame", 0)) or len(ready)
            released = []
            for k, (track, grasp) in enumerate(ready):
                if k >= cap:
                    reject(frame, track, DEFERRED)
                    continue
                reasons[check_lib.Reason.RELEASED.value] += 1
                cls = track.cls
                pkt = packet_lib.make_packet(
                    grasp,
                    cls=cls,
                    class_name=names[cls] if cls < len(names) else str(cls),
                    score=track.score,
                    timestamp=frame.timestamp,
                    track_id=track.track_id,
                    frame_id=frame.frame_id,
                )
                released.append(pkt)
                in_flight[(src, track.track_id)] = frame.frame_id
                logs.write("packets", {**packet_lib.to_dict(pkt), "source_id": src})
            t2 = clock()
            for ex in executors:
                ex.publish(released, frame)
            packets.extend(released)
            t3 = clock()
            rec = {
                "frame_id": frame.frame_id,
                "source_id": src,
                "t_s": frame.timestamp - t0,
                "queue": queue_lengths[-1],
                "detections": len(dets),
                "tracks": len(state.tracks),
                "buffer_in": entered,
                "cache_hits": hits,
                "packets": len(released),
                "pre_s": t_pre,
                "infer_s": t_inf,
                "post_s": t_post,
                "packaging_s": t2 - t1,
                "total_s": t2 - frame.timestamp,
                "publish_s": t3 - t2,
            }
            records.append(rec)
            logs.write("frames", rec)
            poll(clock())
            bar.update(1)
            if progress and t2 - last_postfix > 0.5:
                last_postfix = t2
                total = [r["total_s"] for r in records[-200:]]
                bar.set_postfix(
                    fps=f"{len(records) / max(t2 - t0, 1e-9):.1f}",
                    queue=queue_lengths[-1],
                    p50=f"{1e3 * np.percentile(total, 50):.0f}ms",
                    p99=f"{1e3 * np.percentile(total, 99):.0f}ms",
                    packets=len(packets),
                    dropped=sum(queue.counts[k] for k in ("overflow", "stale", "superseded")),
                )
        end = clock() + drain_s
        while in_flight and executors and clock() < end:
            poll(clock())
            sleep(0.005)
    finally:
        gc.unfreeze()
        bar.close()
        logs.close()
        source.close()
    wall = clock() - t0
    summary = summarise(
        records,
        queue.counts,
        drops,
        reasons,
        packets,
        feedback_records,
        feedback_times,
        queue_lengths,
        read,
        wall,
        fb,
        cfg,
    )
    summary["in_flight_at_end"] = len(in_flight)
    summary["queued_at_end"] = len(queue.frames)
    summary["executors"] = {
        type(ex).__name__: ex.stats() for ex in executors if hasattr(ex, "stats")
    }
    with open(os.path.join(out_dir, "stats.json"), "w", encoding="utf-8") as f:
        json.dump(summary, f, indent=2, sort_keys=True)
    return RunResult(summary, records, packets, feedback_records, out_dir)


def summarise(
    records,
    queue_counts,
    drops,
    reasons,
    packets,
    feedback_records,
    feedback_times,
    queue_lengths,
    read,
    wall_s,
    fb,
    cfg,
) -> dict:
    """The run's statistics: counts, latency percentiles (s), queue, feedback, Eq. 17."""
    results = {r: 0 for r in (*feedback_lib.RESULTS, SKIPPED)}
    for rec in feedback_records:
        results[rec["result"]] += 1
    executed = sum(results[r] for r in feedback_lib.RESULTS)
    out = {
        "frames_read": int(read),
        "frames_processed": len(records),
        "wall_s": float(wall_s),
        "fps": len(records) / wall_s if wall_s > 0 else 0.0,
        "drops": {
            **{k: int(queue_counts.get(k, 0)) for k in ("overflow", "stale", "superseded")},
            **drops,
        },
        "queue": {
            "max": int(max(queue_lengths, default=0)),
            "mean": float(np.mean(queue_lengths)) if queue_lengths else 0.0,
            "size": int(cfg.schedule.queue_size),
        },
        "latency_s": {k: _percentiles([r[k] for r in records]) for k in LATENCY_KEYS},
        "packets": len(packets),
        "reasons": dict(reasons),
        "cache_hit_rate": (
            sum(r["cache_hits"] for r in records) / max(sum(r["buffer_in"] for r in records), 1)
        ),
        "feedback": results,
        "executed": executed,
        "thresholds": {
            "score_threshold": fb.score_threshold,
            "retention_threshold": fb.retention_threshold,
            "priority_boost": dict(fb.priority_boost),
        },
    }
    stats = cost_lib.RunStats(
        inference_s=[r["pre_s"] + r["infer_s"] + r["post_s"] for r in records],
        feedback_times_s=feedback_times,
        executed=executed,
        succeeded=results["success"],
        released=len(packets),
        called=executed,
    )
    try:
        out["cost"] = cost_lib.system_cost(stats, cfg.cost)
    except ValueError as e:  # too few inferences or feedback messages for Eq. 17's terms
        out["cost"] = None
        out["cost_missing"] = str(e)
    return out
