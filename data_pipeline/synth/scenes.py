"""The four industrial scenarios: lay out parts and fixtures, drop them, let them settle.

:func:`simulate_scene` draws a scene in a fresh PyBullet client and returns its
*spec*, a JSON-able dict from which :func:`build_from_spec` rebuilds the same
settled scene (used by the simulated gripper and by evaluation)::

    {"version": 1, "scenario": name, "support_z": m,
     "statics": [{"kind": "box", "half_extents", "pos", "quat", "rgba"} |
                 {"kind": "urdf", "path", "scale", "pos", "quat", "rgba"}],
     "objects": [{"part": <parts.py dict>, "pos": [3], "quat": [4]}],   # settled poses
     "camera": <camera.py dict>, "appearance": {...}}                    # filled by render.py

Scenarios (vocabulary.SCENARIOS):

* ``part_sorting``: parts spread on a table, mostly apart;
* ``in_box``: parts dropped into a tray (pybullet_data ``tray/traybox.urdf``), touching;
* ``assembly``: a workstation with static fixtures (base plate, rail, blocks); parts lie among them;
* ``mixed_stacking``: a settled pile in a small area, heavy occlusion.
"""

from __future__ import annotations

import os

import numpy as np

from data_pipeline.synth import parts as parts_lib
from data_pipeline.synth.bullet import pybullet, pybullet_data
from data_pipeline.vocabulary import PART_CLASSES, SCENARIOS

SPEC_VERSION = 1
SIM_HZ = 240.0
GRAVITY = -9.81
TABLE_HALF = (0.6, 0.6, 0.02)
TRAY_SCALE = 0.65
# traybox.urdf: floor collision box .02 thick centred 0.005 above the origin, walls at ±0.25
# (URDF units, scaled here by TRAY_SCALE).
TRAY_FLOOR_Z = 0.015 * TRAY_SCALE
TRAY_INNER_HALF = 0.2 * TRAY_SCALE
_FAR_AWAY = (0.0, 0.0, 50.0)  # where new bodies wait while their size is measured

# Half size of the square (metres, about the table centre) where parts are dropped, per scenario.
SPREAD_HALF = {
    "part_sorting": 0.15,
    "in_box": TRAY_INNER_HALF - 0.03,
    "assembly": 0.16,
    "mixed_stacking": 0.07,
}


def connect() -> int:
    """A fresh headless PyBullet client (DIRECT: TinyRenderer on CPU, no GUI); returns its id."""
    client = pybullet.connect(pybullet.DIRECT)
    pybullet.setGravity(0, 0, GRAVITY, physicsClientId=client)
    pybullet.setTimeStep(1.0 / SIM_HZ, physicsClientId=client)
    pybullet.setPhysicsEngineParameter(deterministicOverlappingPairs=1, physicsClientId=client)
    return client


def _mix_choice(rng: np.random.Generator, mix, names) -> str:
    weights = np.array([float(mix.get(n, 0.0)) for n in names])
    if weights.sum() <= 0 or (weights < 0).any():
        raise ValueError(
            f"mix weights must be >= 0 with a positive sum, "
            f"got {dict(zip(names, weights, strict=True))}"
        )
    return names[int(rng.choice(len(names), p=weights / weights.sum()))]


_GOLDEN = (np.sqrt(5.0) - 1.0) / 2.0


def scenario_of(scenes_cfg, seed: int, index: int) -> str:
    """Scenario of scene ``index``: a low-discrepancy (golden-ratio) sequence over ``scenario_mix``.

    ``u_i = frac(offset(seed) + i·φ)`` picks the scenario whose cumulative
    weight first exceeds ``u_i``. Unlike independent draws, every run of
    consecutive scenes follows the mix closely (any 8 consecutive scenes of a
    uniform mix hold all four scenarios: the tiny preset covers each), and it
    is still a pure function of ``(seed, index)``.
    """
    weights = np.array([float(scenes_cfg.scenario_mix.get(n, 0.0)) for n in SCENARIOS])
    if weights.sum() <= 0 or (weights < 0).any():
        raise ValueError(
            f"config.scenes.scenario_mix needs weights >= 0 with a positive sum, got {weights}"
        )
    offset = np.random.SeedSequence(int(seed)).generate_state(1)[0] / 2.0**32
    u = (offset + int(index) * _GOLDEN) % 1.0
    cumulative = np.cumsum(weights) / weights.sum()
    return SCENARIOS[min(int(np.searchsorted(cumulative, u, side="right")), len(SCENARIOS) - 1)]


def _static_box(half, pos, rgba, yaw=0.0) -> dict:
    return {
        "kind": "box",
        "half_extents": [float(v) for v in half],
        "pos": [float(v) for v in pos],
        "quat": list(pybullet.getQuaternionFromEuler((0.0, 0.0, float(yaw)))),
        "rgba": [float(v) for v in rgba],
    }


def _statics(rng: np.random.Generator, scenario: str) -> tuple[list[dict], float]:
    """Table (+ tray or fixtures) for ``scenario``: (static specs, support height z of parts)."""
    grey = rng.uniform(0.25, 0.7)
    tint = rng.normal(0, 0.05, 3)
    table = _static_box(
        TABLE_HALF, (0.0, 0.0, -TABLE_HALF[2]), [*np.clip(grey + tint, 0.05, 0.95).tolist(), 1.0]
    )
    statics = [table]
    support_z = 0.0
    if scenario == "in_box":
        colour = [[0.2, 0.3, 0.6], [0.6, 0.6, 0.62], [0.15, 0.15, 0.17], [0.7, 0.5, 0.2]]
        statics.append(
            {
                "kind": "urdf",
                "path": "tray/traybox.urdf",
                "scale": TRAY_SCALE,
                "pos": [0.0, 0.0, 0.0],
                "quat": list(pybullet.getQuaternionFromEuler((0, 0, rng.uniform(-0.3, 0.3)))),
                "rgba": [*colour[rng.integers(4)], 1.0],
            }
        )
        support_z = TRAY_FLOOR_Z
    elif scenario == "assembly":
        fixture_rgba = [*np.clip(rng.uniform(0.2, 0.5, 3), 0, 1).tolist(), 1.0]
        # A base plate along one edge, a rail along another, and 1-3 fixture blocks.
        side = rng.choice([-1.0, 1.0])
        statics.append(_static_box((0.2, 0.05, 0.006), (0.0, side * 0.17, 0.006), fixture_rgba))
        statics.append(_static_box((0.018, 0.16, 0.015), (-side * 0.17, 0.0, 0.015), fixture_rgba))
        for _ in range(int(rng.integers(1, 4))):
            half = rng.uniform([0.015, 0.015, 0.015], [0.035, 0.035, 0.03])
            xy = rng.uniform(-0.13, 0.13, 2)
            statics.append(
                _static_box(half, (xy[0], xy[1], half[2]), fixture_rgba, rng.uniform(0, np.pi))
            )
    return statics, support_z


def create_static(client: int, spec: dict) -> int:
    """Builds one static (fixed) body from its spec; returns the body id."""
    kw = {"physicsClientId": client}
    if spec["kind"] == "urdf":
        body = pybullet.loadURDF(
            os.path.join(pybullet_data.getDataPath(), spec["path"]),
            spec["pos"],
            spec["quat"],
            globalScaling=spec["scale"],
            useFixedBase=True,
            **kw,
        )
    elif spec["kind"] == "box":
        col = pybullet.createCollisionShape(
            pybullet.GEOM_BOX, halfExtents=spec["half_extents"], **kw
        )
        vis = pybullet.createVisualShape(
            pybullet.GEOM_BOX, halfExtents=spec["half_extents"], rgbaColor=spec["rgba"], **kw
        )
        body = pybullet.createMultiBody(0.0, col, vis, spec["pos"], spec["quat"], **kw)
    else:
        raise ValueError(f"unknown static kind {spec['kind']!r} in scene spec")
    pybullet.changeVisualShape(body, -1, rgbaColor=spec["rgba"], **kw)
    pybullet.changeDynamics(body, -1, lateralFriction=0.7, **kw)
    return body


def _resting_quat(part: dict, rng: np.random.Generator, tilt: float) -> tuple[float, ...]:
    """A drop orientation in which the part lands in a stable pose (shafts on their side)."""
    yaw = rng.uniform(-np.pi, np.pi)
    roll, pitch = rng.normal(0.0, tilt, 2)
    if part["class"] == "shaft":
        roll += np.pi / 2
    elif part["class"] == "block":
        roll += rng.integers(4) * np.pi / 2
        pitch += rng.integers(4) * np.pi / 2
    elif part["class"] == "irregular":
        return tuple(pybullet.getQuaternionFromEuler(rng.uniform(-np.pi, np.pi, 3)))
    return tuple(pybullet.getQuaternionFromEuler((roll, pitch, yaw)))


def _footprints_overlap(a, b, margin: float) -> bool:
    """Axis-aligned xy boxes ``(xmin, ymin, xmax, ymax)`` overlap (with ``margin``)."""
    return not (
        a[2] + margin < b[0] or b[2] + margin < a[0] or a[3] + margin < b[1] or b[3] + margin < a[1]
    )


def simulate_scene(
    client: int, scenes_cfg, rng: np.random.Generator, scenario: str
) -> tuple[dict, list[int], list[int]]:
    """Lays out, drops and settles one scene of ``scenario`` in ``client`` (a fresh client).

    Returns (spec without camera/appearance, static body ids (table first),
    body id per spec object).
    Parts are spawned without interpenetration: a part goes where its xy
    footprint is free, or, failing that (and always in ``mixed_stacking``),
    on top of what is already there.
    """
    kw = {"physicsClientId": client}
    statics, support_z = _statics(rng, scenario)
    static_ids = [create_static(client, s) for s in statics]
    lo, hi = (int(v) for v in scenes_cfg.objects_per_scene[scenario])
    n_parts = int(rng.integers(lo, hi + 1))
    half = SPREAD_HALF[scenario]
    pile = scenario == "mixed_stacking"
    tilt = 0.25 if pile else 0.05
    placed: list[tuple[tuple[float, float, float, float], float]] = []  # (xy footprint, top z)
    for static, sid in zip(statics[1:], static_ids[1:], strict=True):
        if static["kind"] == "box":  # fixtures block the floor; the tray does not
            a0, a1 = pybullet.getAABB(sid, **kw)
            placed.append(((a0[0], a0[1], a1[0], a1[1]), a1[2]))
    objects, bodies = [], []
    for _ in range(n_parts):
        part = parts_lib.sample_part(
            _mix_choice(rng, scenes_cfg.class_mix, PART_CLASSES), rng, scenes_cfg.metal_prob
        )
        quat = _resting_quat(part, rng, tilt)
        body = parts_lib.create_part_body(client, part, _FAR_AWAY, quat)
        a0, a1 = (np.asarray(v) for v in pybullet.getAABB(body, **kw))
        off = (a0 + a1) / 2 - np.asarray(_FAR_AWAY)  # AABB centre relative to the body origin
        hx, hy, hz = (a1 - a0) / 2
        xy = None
        for _attempt in range(1 if pile else 25):
            cand = rng.uniform(-half, half, 2)
            box = (cand[0] - hx, cand[1] - hy, cand[0] + hx, cand[1] + hy)
            if not any(_footprints_overlap(box, p[0], 0.004) for p in placed):
                xy, z_bottom = cand, support_z
                break
        if xy is None:  # drop it on top of whatever it overlaps (no interpenetration at spawn)
            xy = rng.uniform(-half, half, 2)
            box = (xy[0] - hx, xy[1] - hy, xy[0] + hx, xy[1] + hy)
            under = [p[1] for p in placed if _footprints_overlap(box, p[0], 0.004)]
            z_bottom = max([support_z, *under]) + 0.003
        centre = np.array([xy[0], xy[1], z_bottom + hz + 0.002])
        pos = centre - off
        pybullet.resetBasePositionAndOrientation(body, pos.tolist(), quat, **kw)
        placed.append(((xy[0] - hx, xy[1] - hy, xy[0] + hx, xy[1] + hy), float(centre[2] + hz)))
        objects.append({"part": part})
        bodies.append(body)
    settle_s = max(float(scenes_cfg.settle_s), 0.5) if pile else float(scenes_cfg.settle_s)
    for _ in range(int(round(settle_s * SIM_HZ))):
        pybullet.stepSimulation(**kw)
    for obj, body in zip(objects, bodies, strict=True):
        pos, quat = pybullet.getBasePositionAndOrientation(body, **kw)
        obj["pos"] = [float(v) for v in pos]
        obj["quat"] = [float(v) for v in quat]
    spec = {
        "version": SPEC_VERSION,
        "scenario": scenario,
        "support_z": float(support_z),
        "statics": statics,
        "objects": objects,
    }
    return spec, static_ids, bodies


def build_from_spec(client: int, spec: dict) -> tuple[list[int], list[int]]:
    """Rebuilds a settled scene in (fresh) ``client``: (static body ids, object body ids).

    Object body ids follow the spec's order. Objects are dynamic, at rest at their settled poses.
    """
    if spec.get("version") != SPEC_VERSION:
        raise ValueError(f"scene spec version {spec.get('version')!r} is not {SPEC_VERSION}")
    static_ids = [create_static(client, s) for s in spec["statics"]]
    bodies = [
        parts_lib.create_part_body(client, o["part"], o["pos"], o["quat"]) for o in spec["objects"]
    ]
    return static_ids, bodies
