"""A simulated parallel-jaw gripper: checks grasps by executing them in PyBullet.

The gripper is one multibody built with ``createMultiBody``: a palm (base) and
two finger links on prismatic joints along the palm's ``x`` (the closing
direction). The palm floats, held by a fixed constraint whose target is moved
(the usual PyBullet way of driving a free-flying end effector); the fingers
are position-controlled with a bounded force, so they stop on contact.

A trial (about 0.55 s of simulated time at 240 Hz):

1. place the open gripper 6 cm above the grasp, fingers around it; a gripper
   that already penetrates something is ``collision_on_approach``;
2. descend along −z of the base to the finger-tip height; if something stops
   the gripper more than 8 mm short it is ``collision_on_approach``;
3. close with a bounded force; fingers that meet (opening < 2 mm) are ``empty_close``;
4. lift 10 cm; success (``ok``) if a part rose more than 5 cm and both fingers
   still touch it, otherwise ``slip``.

Public entry point for evaluation: :func:`execute_grasp`.
"""

from __future__ import annotations

import json

import numpy as np

from data_pipeline.synth import camera as cam_lib
from data_pipeline.synth import scenes as scenes_lib
from data_pipeline.synth.bullet import pybullet

REASONS = ("ok", "collision_on_approach", "empty_close", "slip")

MAX_OPENING_M = 0.10  # widest opening between the finger inner faces
FINGER_THICKNESS_M = 0.010  # along the closing direction
JAW_M = 0.020  # finger width across the closing direction (= label ``h`` in metres)
FINGER_LENGTH_M = 0.060
PALM_HALF_Z_M = 0.010
GRIP_FORCE_N = 40.0
FINGER_SPEED_M_S = 0.25
FINGER_FRICTION = 1.2
DESCEND_BELOW_TOP_M = 0.02  # finger tips go this far below the visible top surface...
SUPPORT_CLEARANCE_M = 0.001  # ...but stop this far above the support (thin plates are 4 mm thick)
PRE_GRASP_M = 0.06
LIFT_M = 0.10

_PARKED = (5.0, 5.0, 1.0)
_TIP_TO_PALM = FINGER_LENGTH_M + PALM_HALF_Z_M  # palm centre height above the finger tips


def build_gripper(client: int) -> tuple[int, int]:
    """Creates the open gripper, parked far away; returns (body id, palm constraint id)."""
    kw = {"physicsClientId": client}
    palm_half = (MAX_OPENING_M / 2 + FINGER_THICKNESS_M, JAW_M / 2 + 0.005, PALM_HALF_Z_M)
    finger_half = (FINGER_THICKNESS_M / 2, JAW_M / 2, FINGER_LENGTH_M / 2)
    palm_col = pybullet.createCollisionShape(pybullet.GEOM_BOX, halfExtents=palm_half, **kw)
    palm_vis = pybullet.createVisualShape(
        pybullet.GEOM_BOX, halfExtents=palm_half, rgbaColor=[0.2, 0.2, 0.2, 1], **kw
    )
    fing_col = pybullet.createCollisionShape(pybullet.GEOM_BOX, halfExtents=finger_half, **kw)
    fing_vis = pybullet.createVisualShape(
        pybullet.GEOM_BOX, halfExtents=finger_half, rgbaColor=[0.8, 0.8, 0.8, 1], **kw
    )
    x_open = MAX_OPENING_M / 2 + FINGER_THICKNESS_M / 2  # finger centre when fully open
    z = -(PALM_HALF_Z_M + FINGER_LENGTH_M / 2)
    body = pybullet.createMultiBody(
        baseMass=0.5,
        baseCollisionShapeIndex=palm_col,
        baseVisualShapeIndex=palm_vis,
        basePosition=_PARKED,
        baseOrientation=(0, 0, 0, 1),
        linkMasses=[0.05, 0.05],
        linkCollisionShapeIndices=[fing_col, fing_col],
        linkVisualShapeIndices=[fing_vis, fing_vis],
        linkPositions=[[-x_open, 0, z], [x_open, 0, z]],
        linkOrientations=[[0, 0, 0, 1]] * 2,
        linkInertialFramePositions=[[0, 0, 0]] * 2,
        linkInertialFrameOrientations=[[0, 0, 0, 1]] * 2,
        linkParentIndices=[0, 0],
        linkJointTypes=[pybullet.JOINT_PRISMATIC] * 2,
        # Joint q > 0 moves each finger inward; q = MAX_OPENING_M / 2 closes the gap completely.
        linkJointAxis=[[1, 0, 0], [-1, 0, 0]],
        **kw,
    )
    for j in (-1, 0, 1):
        pybullet.changeDynamics(
            body, j, lateralFriction=FINGER_FRICTION, spinningFriction=0.01, **kw
        )
    cid = pybullet.createConstraint(
        body, -1, -1, -1, pybullet.JOINT_FIXED, [0, 0, 0], [0, 0, 0], _PARKED, **kw
    )
    pybullet.changeConstraint(cid, maxForce=500.0, **kw)
    return body, cid


def _fingers_q(opening_m: float) -> float:
    return float(np.clip((MAX_OPENING_M - opening_m) / 2, 0.0, MAX_OPENING_M / 2))


def _move_palm(client, body, cid, tip, quat, *, teleport=False):
    palm = [float(tip[0]), float(tip[1]), float(tip[2] + _TIP_TO_PALM)]
    if teleport:
        pybullet.resetBasePositionAndOrientation(body, palm, quat, physicsClientId=client)
        pybullet.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0], physicsClientId=client)
    pybullet.changeConstraint(
        cid,
        jointChildPivot=palm,
        jointChildFrameOrientation=quat,
        maxForce=500.0,
        physicsClientId=client,
    )


def run_trial(
    client: int,
    gripper: tuple[int, int],
    scene_bodies: list[int],
    object_bodies: list[int],
    centre,
    closing_dir,
    opening_m: float,
    support_z: float,
) -> dict:
    """Executes one top-down grasp in ``client`` (scene at rest, gripper parked).

    ``centre`` [3] is the visible top-surface point of the grasp in base
    coordinates, ``closing_dir`` [3] horizontal unit vector, ``opening_m`` the
    initial finger gap. Returns ``{"success", "reason", "object"}`` where
    ``object`` is the index into ``object_bodies`` of the lifted part (-1 if none).
    """
    kw = {"physicsClientId": client}
    body, cid = gripper
    yaw = float(np.arctan2(closing_dir[1], closing_dir[0]))
    quat = pybullet.getQuaternionFromEuler((0.0, 0.0, yaw))
    tip_z = max(float(centre[2]) - DESCEND_BELOW_TOP_M, support_z + SUPPORT_CLEARANCE_M)
    target = np.array([centre[0], centre[1], tip_z], np.float64)
    q_open = _fingers_q(min(opening_m, MAX_OPENING_M))

    def result(ok: bool, reason: str, obj: int = -1) -> dict:
        return {"success": bool(ok), "reason": reason, "object": int(obj)}

    # 1. pre-grasp pose, fingers open to the requested width.
    start = target + [0.0, 0.0, max(PRE_GRASP_M, float(centre[2]) - tip_z + 0.03)]
    _move_palm(client, body, cid, start, quat, teleport=True)
    for j in (0, 1):
        pybullet.resetJointState(body, j, q_open, 0.0, **kw)
        pybullet.setJointMotorControl2(
            body,
            j,
            pybullet.POSITION_CONTROL,
            targetPosition=q_open,
            force=GRIP_FORCE_N,
            maxVelocity=FINGER_SPEED_M_S,
            **kw,
        )
    for b in scene_bodies:
        if any(c[8] < -0.001 for c in pybullet.getClosestPoints(body, b, 0.0, **kw)):
            return result(False, "collision_on_approach")

    # 2. descend.
    steps = 30
    for k in range(1, steps + 1):
        _move_palm(client, body, cid, start + (target - start) * k / steps, quat)
        pybullet.stepSimulation(**kw)
    for _ in range(10):
        pybullet.stepSimulation(**kw)
    reached = pybullet.getBasePositionAndOrientation(body, **kw)[0][2] - _TIP_TO_PALM
    if reached > tip_z + 0.008:
        return result(False, "collision_on_approach")

    # 3. close.
    for j in (0, 1):
        pybullet.setJointMotorControl2(
            body,
            j,
            pybullet.POSITION_CONTROL,
            targetPosition=MAX_OPENING_M / 2,
            force=GRIP_FORCE_N,
            maxVelocity=FINGER_SPEED_M_S,
            **kw,
        )
    for _ in range(40):
        pybullet.stepSimulation(**kw)
    q = [pybullet.getJointState(body, j, **kw)[0] for j in (0, 1)]
    if MAX_OPENING_M - sum(q) < 0.002:
        return result(False, "empty_close")

    # 4. lift and hold.
    z0 = np.array([pybullet.getBasePositionAndOrientation(b, **kw)[0][2] for b in object_bodies])
    lift_steps = 48
    for k in range(1, lift_steps + 1):
        _move_palm(client, body, cid, target + [0.0, 0.0, LIFT_M * k / lift_steps], quat)
        pybullet.stepSimulation(**kw)
    for _ in range(12):
        pybullet.stepSimulation(**kw)
    z1 = np.array([pybullet.getBasePositionAndOrientation(b, **kw)[0][2] for b in object_bodies])
    rise = z1 - z0
    for i in np.argsort(-rise):
        if rise[i] < 0.05:
            break
        b = object_bodies[i]
        if all(pybullet.getContactPoints(body, b, linkIndexA=j, **kw) for j in (0, 1)):
            return result(True, "ok", i)
    return result(False, "slip")


class TrialScene:
    """A settled scene rebuilt from its spec, with a gripper, ready for repeated trials.

    Every trial starts from the same saved state (``saveState``/``restoreState``),
    so trials are independent and deterministic. Use as a context manager.
    """

    def __init__(self, spec: dict):
        self.spec = spec
        self.client = scenes_lib.connect()
        self.static_bodies, self.object_bodies = scenes_lib.build_from_spec(self.client, spec)
        self.gripper = build_gripper(self.client)
        # Let contacts of the rebuilt scene establish before the first trial starts.
        for _ in range(10):
            pybullet.stepSimulation(physicsClientId=self.client)
        self.state = pybullet.saveState(physicsClientId=self.client)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self):
        if self.client is not None:
            pybullet.disconnect(self.client)
            self.client = None

    def execute(self, grasp_px, depth, K, T_base_cam) -> dict:
        """Executes pixel grasp ``(cx, cy, w, h, θ)``; see :func:`execute_grasp`."""
        pybullet.restoreState(self.state, physicsClientId=self.client)
        centre, closing, opening, _ = _grasp_pose(grasp_px, depth, K, T_base_cam)
        return run_trial(
            self.client,
            self.gripper,
            [*self.static_bodies, *self.object_bodies],
            self.object_bodies,
            centre,
            closing,
            opening,
            self.spec["support_z"],
        )


def _grasp_pose(grasp_px, depth, K, T_base_cam):
    """Pixel grasp -> 3-D pose, looking further for valid depth when the centre sits in a hole."""
    depth = np.asarray(depth, np.float32)
    for patch in (2, 5, 10):
        try:
            return cam_lib.pixels_to_grasp_pose(grasp_px, depth, K, T_base_cam, patch=patch)
        except ValueError:
            continue
    return cam_lib.pixels_to_grasp_pose(grasp_px, depth, K, T_base_cam, patch=20)


def execute_grasp(scene_spec: str, grasp_px, depth, K, T_base_cam) -> dict:
    """Executes a pixel grasp in the scene of ``scene_spec`` (a sample's JSON ``scene_spec``).

    ``grasp_px``: ``(cx, cy, w, h, θ)`` pixels/radians (jgrasp.core.geometry); the
    centre's 3-D point comes from ``depth [H, W]`` (metres, 0 = hole; nearby
    valid readings are used) and ``K [3, 3]``, then ``T_base_cam [4, 4]``;
    ``w`` back-projected at that depth is the initial finger opening.
    Returns ``{"success": bool, "reason": "ok" | "collision_on_approach" |
    "empty_close" | "slip", "object": index of the lifted object in the spec or -1}``.
    Raises ``ValueError`` if the depth has no valid reading within 20 px of the centre.
    """
    spec = json.loads(scene_spec) if isinstance(scene_spec, str) else scene_spec
    with TrialScene(spec) as scene:
        return scene.execute(grasp_px, depth, K, T_base_cam)
