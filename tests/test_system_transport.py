"""ZeroMQ transport over loopback: packets a subscriber receives, feedback round trip."""

from __future__ import annotations

import json
import threading
import time

import pytest
import zmq

from jgrasp.core.errors import UserError
from jgrasp.system import config as system_config
from jgrasp.system import packet as packet_lib
from jgrasp.system import runner
from jgrasp.system.transport import TOPIC, ZmqTransport
from tests.helpers import system_standin as st

GRASP = (40.0, 24.0, 8.0, 4.0, 0.3)
LOOPBACK = "tcp://127.0.0.1:*"
TIMEOUT_MS = 5000


def _subscriber(context, endpoint):
    sub = context.socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    sub.setsockopt(zmq.SUBSCRIBE, TOPIC)
    sub.connect(endpoint)
    return sub


def test_subscriber_receives_every_packet_as_valid_json(tmp_path):
    ctx = zmq.Context()
    with ZmqTransport(LOOPBACK) as transport:
        assert transport.pub_endpoint.startswith("tcp://127.0.0.1:")
        sub = _subscriber(ctx, transport.pub_endpoint)
        try:
            assert transport.wait_for_subscriber(5.0)
            # Two sources, so the envelope's source id is checked too.
            res_a = runner.run(
                st.TableSource(5, source_id="camA"),
                st.FixedPredictor([GRASP], [2], [0.9]),
                system_config.get_config(),
                str(tmp_path / "a"),
                executors=[transport],
                progress=False,
            )
            res_b = runner.run(
                st.TableSource(4, source_id="camB"),
                st.FixedPredictor([GRASP, (20.0, 20.0, 6.0, 3.0, -1.0)], [2, 4], [0.9, 0.8]),
                system_config.get_config(),
                str(tmp_path / "b"),
                executors=[transport],
                progress=False,
            )
            got = []
            for _ in range(len(res_a.packets) + len(res_b.packets)):
                assert sub.poll(TIMEOUT_MS, zmq.POLLIN), f"only {len(got)} packets arrived"
                topic, source, body = sub.recv_multipart()
                assert topic == TOPIC
                got.append((source.decode(), packet_lib.from_json(body.decode())))
            assert not sub.poll(100, zmq.POLLIN)  # nothing more than the runs released
        finally:
            sub.close()
    ctx.term()
    want = [("camA", p) for p in res_a.packets] + [("camB", p) for p in res_b.packets]
    assert len(want) == 3 and got == want
    assert transport.stats()["published"] == 3


def test_feedback_round_trip_over_push_pull(tmp_path):
    """An executor thread subscribes, answers each packet over PUSH; the runner applies them."""
    transport = ZmqTransport(LOOPBACK, LOOPBACK)
    ctx = zmq.Context()
    stop = threading.Event()
    seen = []
    sub = _subscriber(ctx, transport.pub_endpoint)
    push = ctx.socket(zmq.PUSH)
    push.setsockopt(zmq.LINGER, 0)
    push.connect(transport.feedback_endpoint)

    def executor():
        while not stop.is_set():
            if sub.poll(50, zmq.POLLIN):
                _, source, body = sub.recv_multipart()
                p = packet_lib.from_json(body.decode())
                seen.append(p)
                push.send(
                    json.dumps(
                        {
                            "track_id": p.track_id,
                            "frame_id": p.frame_id,
                            "source_id": source.decode(),
                            "result": "success",
                        }
                    ).encode()
                )

    try:
        assert transport.wait_for_subscriber(5.0)
        thread = threading.Thread(target=executor, daemon=True)
        thread.start()
        cfg = system_config.get_config()
        res = runner.run(
            st.TableSource(12),
            st.FixedPredictor([GRASP], [0], [0.9]),
            cfg,
            str(tmp_path),
            executors=[transport],
            drain_s=5.0,
            progress=False,
        )
        stop.set()
        thread.join(timeout=5.0)
        assert not thread.is_alive()
    finally:
        stop.set()
        sub.close()
        push.close()
        ctx.term()
        transport.close()
    s = res.summary
    assert len(res.packets) >= 1 and seen == res.packets
    assert s["feedback"]["success"] == len(res.packets) and s["in_flight_at_end"] == 0
    assert s["thresholds"]["score_threshold"] == pytest.approx(
        max(
            cfg.check.min_score + len(res.packets) * cfg.feedback.success[0],
            cfg.feedback.score_range[0],
        )
    )
    assert s["executors"]["ZmqTransport"]["feedback_received"] == len(res.packets)


def test_malformed_feedback_is_counted_not_fatal():
    with ZmqTransport(LOOPBACK, LOOPBACK) as transport:
        ctx = zmq.Context()
        push = ctx.socket(zmq.PUSH)
        push.setsockopt(zmq.LINGER, 0)
        push.connect(transport.feedback_endpoint)
        good = {"track_id": 1, "frame_id": 2, "source_id": "cam0", "result": "slip"}
        for msg in (
            b"not json",
            json.dumps({"track_id": 1}).encode(),
            json.dumps({**good, "result": "exploded"}).encode(),
            json.dumps(good).encode(),
        ):
            push.send(msg)
        got = []
        for _ in range(100):  # bounded: messages arrive within milliseconds on loopback
            got += transport.poll_feedback()
            if transport.received == 4:
                break
            time.sleep(0.02)
        push.close()
        ctx.term()
        assert got == [good]
        stats = transport.stats()
        assert stats["feedback_received"] == 4 and stats["feedback_malformed"] == 3
        assert any("exploded" in e for e in stats["first_errors"])
        assert any("missing fields" in e for e in stats["first_errors"])


def test_bind_error_names_the_endpoint():
    with pytest.raises(UserError, match="tcp://127.0.0.1:notaport"):
        ZmqTransport("tcp://127.0.0.1:notaport")
