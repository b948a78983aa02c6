"""Task packets out and executor feedback in over ZeroMQ: the runner's link to a real robot cell.

Packets go out on a PUB socket (an XPUB, so the runner can wait until a
subscriber is there: ZeroMQ drops what a PUB sends before a subscription
arrives). Each packet is one three-part message::

    [b"packet", source_id (UTF-8), packet JSON]      # the JSON of jgrasp.system.packet (schema v1)

so a subscriber filters on the prefix ``b"packet"`` and validates the JSON with
:func:`jgrasp.system.packet.from_json`. Feedback comes in on a PULL socket
(executors PUSH), one JSON object per message, as
:func:`jgrasp.system.runner.parse_feedback` reads it::

    {"track_id": 3, "frame_id": 41, "source_id": "cam0", "result": "success" | "slip" | "miss"
     | "collision" | "skipped"}

A malformed feedback message does not stop the stream: it is counted and its
error kept (:meth:`ZmqTransport.stats`). Endpoints are ZeroMQ addresses, e.g.
``tcp://127.0.0.1:5556``; a port ``*`` binds a free one (see ``pub_endpoint``).
"""

from __future__ import annotations

import json

import zmq

from jgrasp.core.errors import UserError
from jgrasp.system import packet as packet_lib
from jgrasp.system import runner

TOPIC = b"packet"


class ZmqTransport:
    """An executor for :func:`jgrasp.system.runner.run` over ZeroMQ; close it (or use ``with``).

    Binds the packet PUB socket on ``pub_endpoint`` and, when given, the feedback PULL socket
    on ``feedback_endpoint``.
    """

    def __init__(self, pub_endpoint: str, feedback_endpoint: str = "", *, linger_ms: int = 200):
        self.context = zmq.Context()
        self.pub = self.context.socket(zmq.XPUB)
        self.pub.setsockopt(zmq.LINGER, linger_ms)
        self.pub.setsockopt(zmq.SNDHWM, 10000)
        self.pull = None
        self.pub_endpoint = self._bind(self.pub, pub_endpoint, "packet")
        self.feedback_endpoint = ""
        if feedback_endpoint:
            self.pull = self.context.socket(zmq.PULL)
            self.pull.setsockopt(zmq.LINGER, 0)
            self.feedback_endpoint = self._bind(self.pull, feedback_endpoint, "feedback")
        self.subscribers = 0
        self.published = 0
        self.received = 0
        self.errors: list[str] = []

    def _bind(self, socket, endpoint: str, what: str) -> str:
        """Binds ``socket`` on ``endpoint``; returns the endpoint it got (a ``*`` port resolved).

        A failed bind closes the transport and raises a UserError naming the endpoint.
        """
        try:
            socket.bind(endpoint)
        except zmq.ZMQError as e:
            self.close()
            raise UserError(f"cannot bind the {what} socket on {endpoint}: {e}") from e
        return socket.getsockopt_string(zmq.LAST_ENDPOINT)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _read_subscriptions(self, timeout_ms: int) -> None:
        while self.pub.poll(timeout_ms, zmq.POLLIN):
            msg = self.pub.recv()
            if msg[:1] == b"\x01":
                self.subscribers += 1
            elif msg[:1] == b"\x00":
                self.subscribers = max(self.subscribers - 1, 0)
            timeout_ms = 0

    def wait_for_subscriber(self, timeout_s: float) -> bool:
        """Blocks until a subscriber has subscribed (or ``timeout_s`` s passed); True if one has."""
        deadline_ms = int(timeout_s * 1000)
        step = 20
        waited = 0
        while self.subscribers == 0 and waited <= deadline_ms:
            self._read_subscriptions(step)
            waited += step
        return self.subscribers > 0

    def publish(self, packets, frame) -> None:
        """Sends each packet of ``frame`` (its ``source_id`` in the envelope)."""
        self._read_subscriptions(0)
        for p in packets:
            self.pub.send_multipart(
                [TOPIC, frame.source_id.encode(), packet_lib.to_json(p).encode()]
            )
            self.published += 1

    def poll_feedback(self) -> list[dict]:
        """Every feedback message waiting now (non-blocking); malformed ones are only counted."""
        out = []
        while self.pull is not None and self.pull.poll(0, zmq.POLLIN):
            raw = self.pull.recv()
            self.received += 1
            try:
                out.append(
                    runner.parse_feedback(json.loads(raw), f"feedback on {self.feedback_endpoint}")
                )
            except (
                json.JSONDecodeError,
                UnicodeDecodeError,
                runner.FeedbackError,
                TypeError,
                ValueError,
            ) as e:
                self.errors.append(f"{type(e).__name__}: {e}")
        return out

    def stats(self) -> dict:
        return {
            "published": self.published,
            "feedback_received": self.received,
            "feedback_malformed": len(self.errors),
            "first_errors": self.errors[:5],
            "pub_endpoint": self.pub_endpoint,
            "feedback_endpoint": self.feedback_endpoint,
        }

    def close(self) -> None:
        for sock in (getattr(self, "pub", None), getattr(self, "pull", None)):
            if sock is not None:
                sock.close()
        self.context.term()
