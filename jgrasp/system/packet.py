"""Eq. 16: a released target as a task packet in the robot's base frame.

Position. ``p = R_cb (d K⁻¹ ũ) + t_cb``: the grasp centre pixel back-projected
at its depth through the camera-to-base extrinsics. That is
:func:`data_pipeline.synth.camera.backproject`, reached through
:func:`~data_pipeline.synth.camera.pixels_to_grasp_pose`, the project's one
pixel-rectangle -> 3-D grasp mapping (the inverse of
:func:`~data_pipeline.synth.camera.grasp_pose_to_pixels`); the depth is read
by :func:`~data_pipeline.synth.camera.centre_depth`.

Yaw. The paper writes ``θ + atan2(r21, r11)``. That is wrong here twice:

* this repo's θ is measured clockwise on screen (image ``y`` down), and a
  camera looking down at the table sees the base's ``x-y`` plane mirrored
  (its ``z`` points into the table): for a straight-down camera whose ``x``
  axis is at base angle φ the closing direction's yaw is ``φ - θ``, not
  ``φ + θ``;
* on a tilted camera perspective changes angles, so no image-angle offset is
  right for every θ.

So the yaw is derived by projecting the closing direction: the rays through the
closing segment's two image end points are intersected with the horizontal
plane through the 3-D centre (the grasp is top-down), and the yaw is the base
angle of the segment they span, ``atan2(Δy, Δx)``, π-periodic, kept in
``[-π/2, π/2)`` like θ. The opening width is that segment's length (m).

The packet is a versioned, typed record (:class:`TaskPacket`) with a JSON
schema (:data:`JSON_SCHEMA`): what an executor receives, one JSON object per
packet. ``version`` changes whenever a field changes meaning.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping

import numpy as np

from data_pipeline.synth import camera as cam_lib
from jgrasp.core import geometry

SCHEMA_VERSION = 1


class PacketError(ValueError):
    """A JSON task packet that does not follow :data:`JSON_SCHEMA`."""


@dataclasses.dataclass(frozen=True)
class BaseGrasp:
    """A grasp in the base frame: ``position [3]`` m, ``closing [3]`` unit horizontal,
    ``yaw`` rad of ``closing`` in [-π/2, π/2), ``opening`` and ``jaw`` m (the jaw only
    approximate on a tilted camera, see :func:`~data_pipeline.synth.camera.pixels_to_grasp_pose`;
    the gripper's fingers fix it anyway, so it is not in the packet)."""

    position: np.ndarray
    closing: np.ndarray
    yaw: float
    opening: float
    jaw: float


@dataclasses.dataclass(frozen=True)
class TaskPacket:
    """One released grasp target (Eq. 16's ``T_i``).

    ``position`` (x, y, z) m and ``yaw`` rad (π-periodic, [-π/2, π/2), from base
    ``+x`` towards ``+y``) in the robot base frame; ``opening`` the jaw opening,
    m; ``cls``/``class_name`` the voted class;
    ``score`` the track's presence score in [0, 1]; ``timestamp`` the capture
    time of the frame it comes from, s; ``track_id``, ``frame_id`` its track and
    frame; ``version`` :data:`SCHEMA_VERSION`.
    """

    position: tuple[float, float, float]
    yaw: float
    opening: float
    cls: int
    class_name: str
    score: float
    timestamp: float
    track_id: int
    frame_id: int
    version: int = SCHEMA_VERSION


JSON_SCHEMA: dict = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "$id": "jgrasp/task-packet",
    "title": "jgrasp task packet",
    "type": "object",
    "additionalProperties": False,
    "required": [f.name for f in dataclasses.fields(TaskPacket)],
    "properties": {
        "position": {
            "type": "array",
            "items": {"type": "number"},
            "minItems": 3,
            "maxItems": 3,
            "description": "grasp centre (x, y, z) in the robot base frame, m",
        },
        "yaw": {
            "type": "number",
            "minimum": -np.pi / 2,
            "exclusiveMaximum": np.pi / 2,
            "description": "closing direction from base +x towards +y, rad, π-periodic",
        },
        "opening": {"type": "number", "exclusiveMinimum": 0, "description": "jaw opening, m"},
        "cls": {"type": "integer", "minimum": 0, "description": "class index"},
        "class_name": {"type": "string"},
        "score": {"type": "number", "minimum": 0, "maximum": 1, "description": "presence score"},
        "timestamp": {"type": "number", "description": "capture time of the source frame, s"},
        "track_id": {"type": "integer", "minimum": 0},
        "frame_id": {"type": "integer", "minimum": 0},
        "version": {"type": "integer", "const": SCHEMA_VERSION},
    },
}

_PY_TYPES = {"number": (int, float), "integer": (int,), "string": (str,), "array": (list,)}


def _check_value(name: str, value, spec: Mapping) -> None:
    kind = spec["type"]
    if isinstance(value, bool) or not isinstance(value, _PY_TYPES[kind]):
        raise PacketError(f"task packet field {name!r}: expected {kind}, got {value!r}")
    if kind == "array":
        if not spec["minItems"] <= len(value) <= spec["maxItems"]:
            raise PacketError(
                f"task packet field {name!r}: expected {spec['minItems']} items, got {len(value)}"
            )
        for i, item in enumerate(value):
            _check_value(f"{name}[{i}]", item, spec["items"])
        return
    if kind in ("number", "integer") and not np.isfinite(value):
        raise PacketError(f"task packet field {name!r} is not finite: {value!r}")
    bounds = (
        ("minimum", np.less),
        ("maximum", np.greater),
        ("exclusiveMinimum", np.less_equal),
        ("exclusiveMaximum", np.greater_equal),
    )
    for key, out_of_range in bounds:
        if key in spec and out_of_range(value, spec[key]):
            raise PacketError(f"task packet field {name!r} = {value!r} violates {key} {spec[key]}")
    if "const" in spec and value != spec["const"]:
        raise PacketError(
            f"task packet field {name!r} = {value!r}, this reader knows {spec['const']}"
        )


def validate(d: Mapping) -> None:
    """Checks ``d`` against :data:`JSON_SCHEMA`; raises :class:`PacketError` naming the field."""
    if not isinstance(d, Mapping):
        raise PacketError(f"task packet must be a JSON object, got {type(d).__name__}")
    props = JSON_SCHEMA["properties"]
    missing = [k for k in JSON_SCHEMA["required"] if k not in d]
    extra = [k for k in d if k not in props]
    if missing or extra:
        raise PacketError(f"task packet: missing fields {missing}, unknown fields {extra}")
    for name, spec in props.items():
        _check_value(name, d[name], spec)


def to_dict(packet: TaskPacket) -> dict:
    d = dataclasses.asdict(packet)
    d["position"] = [float(v) for v in packet.position]
    return d


def to_json(packet: TaskPacket) -> str:
    """One JSON object (keys sorted), valid under :data:`JSON_SCHEMA`."""
    d = to_dict(packet)
    validate(d)
    return json.dumps(d, sort_keys=True)


def from_json(text: str) -> TaskPacket:
    """Parses and validates one JSON packet."""
    try:
        d = json.loads(text)
    except json.JSONDecodeError as e:
        raise PacketError(f"task packet is not JSON: {e}") from e
    validate(d)
    return TaskPacket(**{**d, "position": tuple(float(v) for v in d["position"])})


def yaw_of(closing) -> float:
    """Base-frame yaw (rad, [-π/2, π/2)) of a closing direction ``[3]``; π-periodic."""
    c = np.asarray(closing, np.float64)
    return float(geometry.wrap_angle(np.arctan2(c[1], c[0])))


def to_base(
    box_px, depth: np.ndarray, K: np.ndarray, T_base_cam: np.ndarray, patch: int = 2
) -> BaseGrasp:
    """Eq. 16: a pixel grasp + the depth image -> :class:`BaseGrasp`.

    ``box_px [5]`` (cx, cy, w, h px, θ rad), ``depth [H, W]`` (m), ``K [3, 3]``
    intrinsics (px), ``T_base_cam [4, 4]`` camera -> base (m).
    Raises ``ValueError`` where no valid depth lies within ``patch`` px of the centre
    (:mod:`jgrasp.system.check` turns that into a counted reason before it gets here).
    """
    centre, closing, opening, jaw = cam_lib.pixels_to_grasp_pose(
        box_px, depth, K, T_base_cam, patch=patch
    )
    return BaseGrasp(
        position=centre, closing=closing, yaw=yaw_of(closing), opening=opening, jaw=jaw
    )


def make_packet(
    grasp: BaseGrasp,
    *,
    cls: int,
    class_name: str,
    score: float,
    timestamp: float,
    track_id: int,
    frame_id: int,
) -> TaskPacket:
    """Packs a base-frame grasp and its track's class, score and ids (see :class:`TaskPacket`)."""
    return TaskPacket(
        position=tuple(float(v) for v in grasp.position),
        yaw=float(grasp.yaw),
        opening=float(grasp.opening),
        cls=int(cls),
        class_name=str(class_name),
        score=float(np.clip(score, 0.0, 1.0)),
        timestamp=float(timestamp),
        track_id=int(track_id),
        frame_id=int(frame_id),
    )
