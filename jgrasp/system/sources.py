"""Frame sources of the stream runner: a folder of RGB-D frames, and the closed-loop synthetic cell.

Both follow :mod:`jgrasp.system.frames` (``read(now)``, ``close()``); the cell is
an executor as well (``publish``, ``poll_feedback``, :mod:`jgrasp.system.runner`).

Folder (:class:`FolderSource`). The images and their depth files are found and
read by :mod:`jgrasp.export.inputs` (the ``jgrasp predict`` rules: ``foo.png`` +
``foo_depth.png`` / ``.tiff`` / ``.npy`` ...). The camera comes from
``camera.json`` or ``camera.yaml`` in the folder::

    {"K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],        # px
     "T_base_cam": [[...4...], ..., [0, 0, 0, 1]],       # camera -> base, m (OpenCV camera axes)
     "source_id": "cam0"}                                # optional

Synthetic cell (:class:`SyntheticCell`). One PyBullet world holding a scene
of the generator (:func:`data_pipeline.synth.scenes.simulate_scene`, its camera
and appearance from :mod:`data_pipeline.synth.render`) and the simulated
gripper (:mod:`data_pipeline.synth.gripper`). Every ``read`` renders the world
as it is now with :func:`~data_pipeline.synth.render.render_scene` (fresh RGB
and depth sensor noise each frame) through a camera whose eye and target are
jittered by ``cell.camera_jitter_m`` (σ, m): the frame carries the *nominal*
``K`` and ``T_base_cam``, as a calibrated camera on a vibrating mount would, so
jitter shows up as position error of the packets. ``publish`` executes the best
``cell.executions_per_frame`` packets of a frame in the same world (the
packet's base-frame position, yaw and opening go to
:func:`~data_pipeline.synth.gripper.run_trial`; nothing else of the image is
used): a lifted part is removed, the gripper is parked, the rest settles for
``cell.settle_s``, and the next frames show the new scene. The other packets
of the frame are answered ``skipped``. Results map as gripper ``ok`` ->
``success``, ``slip`` -> ``slip``, ``empty_close`` -> ``miss``,
``collision_on_approach`` -> ``collision``. A scene ends when no part is
visible any more, after ``cell.max_attempts_per_scene`` executions, or after
``cell.max_idle_frames`` frames without one (what is left cannot be grasped); the next
scene index follows (scene ``i`` is laid out from the generator's random streams
of scene ``i``, in the configured scenario or the generator's scenario sequence;
by default the cell starts after the dataset's last index, :func:`first_scene`).
"""

from __future__ import annotations

import dataclasses
import json
import os

import ml_collections
import numpy as np
import yaml

from data_pipeline.synth import camera as cam_lib
from data_pipeline.synth import gripper as gripper_lib
from data_pipeline.synth import labels as labels_lib
from data_pipeline.synth import render as render_lib
from data_pipeline.synth import scenes as scenes_lib
from data_pipeline.synth.bullet import pybullet
from data_pipeline.vocabulary import class_id
from jgrasp.core.errors import UserError
from jgrasp.export import inputs
from jgrasp.system.frames import SensorFrame

CAMERA_FILES = ("camera.json", "camera.yaml", "camera.yml")
GRIPPER_TO_RESULT = {
    "ok": "success",
    "slip": "slip",
    "empty_close": "miss",
    "collision_on_approach": "collision",
}
_PARK = (5.0, 5.0, 1.0)  # far outside every camera frustum


def read_camera_file(folder: str) -> dict:
    """``{"K" [3, 3], "T_base_cam" [4, 4] float64, "source_id"}`` from the folder's camera file."""
    path = next(
        (os.path.join(folder, n) for n in CAMERA_FILES if os.path.isfile(os.path.join(folder, n))),
        None,
    )
    if path is None:
        raise FileNotFoundError(
            f"{folder}: no {' / '.join(CAMERA_FILES)} with the camera's K and "
            "T_base_cam next to the frames"
        )
    with open(path, encoding="utf-8") as f:
        try:
            d = json.load(f) if path.endswith(".json") else yaml.safe_load(f)
        except (json.JSONDecodeError, yaml.YAMLError) as e:
            raise UserError(f"{path}: not readable ({e})") from e
    if not isinstance(d, dict) or "K" not in d or "T_base_cam" not in d:
        raise UserError(f"{path}: needs the keys K ([3, 3], px) and T_base_cam ([4, 4], m)")
    K, T = np.asarray(d["K"], np.float64), np.asarray(d["T_base_cam"], np.float64)
    if (
        K.shape != (3, 3)
        or T.shape != (4, 4)
        or not (np.isfinite(K).all() and np.isfinite(T).all())
    ):
        raise UserError(
            f"{path}: K must be a finite [3, 3] and T_base_cam a finite [4, 4], got "
            f"{K.shape} and {T.shape}"
        )
    if not np.allclose(T[3], [0, 0, 0, 1]) or not np.allclose(
        T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-4
    ):
        raise UserError(
            f"{path}: T_base_cam is not a rigid transform (rotation and [0, 0, 0, 1] last row)"
        )
    return {"K": K, "T_base_cam": T, "source_id": str(d.get("source_id", "cam0"))}


class FolderSource:
    """The RGB-D frames of a folder in name order (``loop``: start again at the end)."""

    def __init__(self, folder: str, *, loop: bool = False):
        if not os.path.isdir(folder):
            raise FileNotFoundError(f"{folder}: no such folder of RGB-D frames")
        self.folder, self.loop = folder, loop
        self.camera = read_camera_file(folder)
        self.paths = inputs.list_images(folder)
        if not self.paths:
            raise FileNotFoundError(
                f"{folder}: no images ({', '.join(inputs.IMAGE_EXTENSIONS)}) in this folder"
            )
        self._next = 0

    def __len__(self) -> int:
        return len(self.paths)

    def read(self, now: float) -> SensorFrame | None:
        k = self._next
        if k >= len(self.paths) and not self.loop:
            return None
        self._next += 1
        path = self.paths[k % len(self.paths)]
        obs = inputs.read_observation(path, want_depth=True)
        if obs.depth is None:
            raise FileNotFoundError(
                f"{path}: no depth file beside it (foo.png -> foo_depth.png / .tiff / .npy); "
                "the stream needs depth for the task packets"
            )
        return SensorFrame(
            rgb=obs.rgb,
            depth=obs.depth,
            K=self.camera["K"],
            T_base_cam=self.camera["T_base_cam"],
            timestamp=float(now),
            frame_id=k,
            source_id=self.camera["source_id"],
            name=path,
        )

    def close(self) -> None:
        pass


class ReplaySource:
    """Recorded frames again, in order and looped, each with a new frame id and timestamp.

    The timestamp is the runner's. For overload runs: a source that costs nothing per frame.
    ``invalid_every``: every n-th frame's depth is replaced by NaN (a sensor dropout), 0 = never.
    """

    def __init__(self, frames, *, loop: bool = True, invalid_every: int = 0):
        self.frames, self.loop, self.invalid_every = list(frames), loop, int(invalid_every)
        if not self.frames:
            raise ValueError("replay needs at least one frame")
        self._next = 0

    def read(self, now: float) -> SensorFrame | None:
        k = self._next
        if k >= len(self.frames) and not self.loop:
            return None
        self._next += 1
        f = self.frames[k % len(self.frames)]
        depth = f.depth
        if self.invalid_every and k % self.invalid_every == 0:
            depth = np.full_like(f.depth, np.nan)
        return dataclasses.replace(
            f,
            depth=depth,
            timestamp=float(now),
            frame_id=k,
            extras={**f.extras, "depth_dropout": depth is not f.depth},
        )

    def close(self) -> None:
        pass


def with_cell_cap(system_cfg: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """A copy of ``config.system`` whose unset ``stream.max_packets_per_frame`` (0) is the cell's
    ``executions_per_frame``: the cell is not handed packets it would only skip."""
    cfg = ml_collections.ConfigDict(system_cfg.to_dict())
    if not int(cfg.stream.max_packets_per_frame):
        cfg.stream.max_packets_per_frame = int(cfg.cell.executions_per_frame)
    return cfg


def first_scene(scenes_cfg: ml_collections.ConfigDict, cell_cfg: ml_collections.ConfigDict) -> int:
    """``cell.first_scene``, with -1 meaning ``scenes.num_scenes``: the first scene index after the
    experiment's dataset, so the cell shows scenes the model was not trained on."""
    first = int(cell_cfg.first_scene)
    return int(scenes_cfg.num_scenes) if first < 0 else first


class SyntheticCell:
    """The closed-loop simulated cell (module docstring): a frame source and an executor.

    ``scenes_cfg``: ``config.scenes`` (image size, sensor noise, part mix); ``seed``: the
    generator seed; ``cell_cfg``: ``config.system.cell``.
    """

    def __init__(
        self,
        scenes_cfg: ml_collections.ConfigDict,
        seed: int,
        cell_cfg: ml_collections.ConfigDict,
        source_id: str = "cell0",
    ):
        self.scenes_cfg, self.seed, self.cfg, self.source_id = (
            scenes_cfg,
            int(seed),
            cell_cfg,
            source_id,
        )
        self.rng = np.random.default_rng(np.random.SeedSequence((self.seed, 7919)))
        self.client = None
        self.scene_index = first_scene(scenes_cfg, cell_cfg) - 1
        self.frame_id = 0
        self.pending: list[dict] = []
        self.log: list[dict] = []  # one record per execution
        self.scenes_started = 0
        self.scenes_cleared = 0
        self.done = False
        self._new_scene()

    # ---------------------------------------------------------------- scene life cycle

    def _new_scene(self) -> None:
        if self.client is not None:
            pybullet.disconnect(self.client)
        self.scene_index += 1
        self.scenes_started += 1
        layout_rng, render_rng = (
            np.random.default_rng(s)
            for s in np.random.SeedSequence((self.seed, self.scene_index)).spawn(2)
        )
        scenario = self.cfg.scenario or scenes_lib.scenario_of(
            self.scenes_cfg, self.seed, self.scene_index
        )
        self.client = scenes_lib.connect()
        spec, self.static_bodies, self.bodies = scenes_lib.simulate_scene(
            self.client, self.scenes_cfg, layout_rng, scenario
        )
        spec["camera"] = render_lib.sample_camera(render_rng, self.scenes_cfg, spec["support_z"])
        spec["appearance"] = render_lib.sample_appearance(render_rng)
        self.spec = spec
        self.gripper = gripper_lib.build_gripper(self.client)
        self.K = cam_lib.intrinsics(spec["camera"])
        self.T_base_cam = cam_lib.extrinsics(spec["camera"])
        self.attempts = 0
        self.idle_frames = 0

    def _sync_poses(self) -> None:
        for obj, body in zip(self.spec["objects"], self.bodies, strict=True):
            pos, quat = pybullet.getBasePositionAndOrientation(body, physicsClientId=self.client)
            obj["pos"], obj["quat"] = list(pos), list(quat)

    def _jittered_camera(self) -> dict:
        cam = dict(self.spec["camera"])
        sigma = float(self.cfg.camera_jitter_m)
        cam["eye"] = (np.asarray(cam["eye"]) + self.rng.normal(0, sigma, 3)).tolist()
        cam["target"] = (np.asarray(cam["target"]) + self.rng.normal(0, sigma, 3)).tolist()
        return cam

    def _render(self) -> dict:
        """Renders the world as it is.

        render_scene's amodal pass moves bodies, so the state is saved and restored around it.
        """
        state = pybullet.saveState(physicsClientId=self.client)
        try:
            spec = {**self.spec, "camera": self._jittered_camera()}
            rendered = render_lib.render_scene(
                self.client, spec, self.bodies, self.static_bodies, self.rng, self.scenes_cfg
            )
        finally:
            pybullet.restoreState(state, physicsClientId=self.client)
            pybullet.removeState(state, physicsClientId=self.client)
        return rendered

    def _visible(self, rendered: dict) -> np.ndarray:
        min_px = (
            float(self.scenes_cfg.min_visible_px) * (int(self.scenes_cfg.image_size) / 320.0) ** 2
        )
        counts = np.array([(rendered["visible"] == i + 1).sum() for i in range(len(self.bodies))])
        return counts >= max(min_px, 1.0)

    # ---------------------------------------------------------------- source

    def read(self, now: float) -> SensorFrame | None:
        if self.done:
            return None
        self._sync_poses()
        rendered = self._render()
        visible = self._visible(rendered)
        self.idle_frames += 1
        if (
            not visible.any()
            or self.attempts >= int(self.cfg.max_attempts_per_scene)
            or self.idle_frames > int(self.cfg.max_idle_frames)
        ):
            self.scenes_cleared += int(not visible.any())
            if self.cfg.max_scenes and self.scenes_started >= int(self.cfg.max_scenes):
                self.done = True
                return None
            self._new_scene()
            return self.read(now)
        extras = {
            "scene": self.scene_index,
            "scenario": self.spec["scenario"],
            "parts": len(self.bodies),
        }
        if (
            self.cfg.truth
        ):  # the generator's own labels of this very render (an oracle stand-in reads them)
            # Same candidates for the same part poses: a fixed stream per scene, not per frame.
            label_rng = np.random.default_rng(
                np.random.SeedSequence((self.seed, self.scene_index, 1))
            )
            grasps, owners, quality = labels_lib.geometric_grasps(
                self.spec,
                rendered,
                visible,
                label_rng,
                int(self.scenes_cfg.candidates_per_object),
                float(self.scenes_cfg.min_quality),
                str(self.scenes_cfg.grasp_positions),
                str(self.scenes_cfg.mesh_opening),
                str(self.scenes_cfg.mesh_closing),
                str(self.scenes_cfg.square_closing),
                float(self.scenes_cfg.get("grasp_spacing_m", 0.0)),
                str(self.scenes_cfg.get("grasp_height", "box_top")),
                closing_step_deg=float(self.scenes_cfg.get("closing_step_deg", 0.0)),
            )
            extras["truth"] = {
                "grasps": grasps,
                "object": owners,
                "quality": quality,
                "cls": np.array(
                    [class_id(self.spec["objects"][i]["part"]["class"]) for i in owners], np.int64
                ),
            }
        frame = SensorFrame(
            rgb=rendered["rgb"],
            depth=rendered["depth"],
            K=self.K,
            T_base_cam=self.T_base_cam,
            timestamp=float(now),
            frame_id=self.frame_id,
            source_id=self.source_id,
            name=f"{self.source_id} scene {self.scene_index} frame {self.frame_id}",
            extras=extras,
        )
        self.frame_id += 1
        return frame

    # ---------------------------------------------------------------- executor

    def publish(self, packets, frame: SensorFrame) -> None:
        n = int(self.cfg.executions_per_frame)
        for k, p in enumerate(packets):
            msg = {"track_id": p.track_id, "frame_id": p.frame_id, "source_id": frame.source_id}
            if k >= n or frame.extras.get("scene") != self.scene_index:
                self.pending.append({**msg, "result": "skipped"})
                continue
            self.pending.append({**msg, **self.execute(p)})

    def execute(self, packet) -> dict:
        """Runs one packet in the world; removes a lifted part and lets the rest settle.

        Returns ``{"result", "reason", "scene", "part_class"}`` (``part_class``: what was lifted,
        or "").
        """
        kw = {"physicsClientId": self.client}
        closing = np.array([np.cos(packet.yaw), np.sin(packet.yaw), 0.0])
        out = gripper_lib.run_trial(
            self.client,
            self.gripper,
            [*self.static_bodies, *self.bodies],
            self.bodies,
            np.asarray(packet.position, np.float64),
            closing,
            float(packet.opening),
            float(self.spec["support_z"]),
        )
        self.attempts += 1
        self.idle_frames = 0
        lifted = ""
        if out["success"]:
            i = out["object"]
            lifted = self.spec["objects"][i]["part"]["class"]
            pybullet.removeBody(self.bodies[i], **kw)
            del self.bodies[i]
            del self.spec["objects"][i]
        self._park_gripper()
        for _ in range(int(round(float(self.cfg.settle_s) * scenes_lib.SIM_HZ))):
            pybullet.stepSimulation(**kw)
        rec = {
            "result": GRIPPER_TO_RESULT[out["reason"]],
            "reason": out["reason"],
            "scene": self.scene_index,
            "part_class": lifted,
        }
        self.log.append(rec)
        return rec

    def _park_gripper(self) -> None:
        kw = {"physicsClientId": self.client}
        body, cid = self.gripper
        pybullet.resetBasePositionAndOrientation(body, _PARK, (0, 0, 0, 1), **kw)
        pybullet.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0], **kw)
        pybullet.changeConstraint(
            cid,
            jointChildPivot=_PARK,
            jointChildFrameOrientation=(0, 0, 0, 1),
            maxForce=500.0,
            **kw,
        )
        for j in (0, 1):
            pybullet.resetJointState(body, j, 0.0, 0.0, **kw)
            pybullet.setJointMotorControl2(
                body,
                j,
                pybullet.POSITION_CONTROL,
                targetPosition=0.0,
                force=gripper_lib.GRIP_FORCE_N,
                **kw,
            )

    def poll_feedback(self) -> list[dict]:
        out, self.pending = self.pending, []
        return out

    def stats(self) -> dict:
        """Executions by result, success rate, longest success streak, scenes started / cleared."""
        results = [r["result"] for r in self.log]
        streak = best = 0
        for r in results:
            streak = streak + 1 if r == "success" else 0
            best = max(best, streak)
        return {
            "executed": len(results),
            "by_result": {k: results.count(k) for k in GRIPPER_TO_RESULT.values()},
            "task_success_rate": results.count("success") / len(results) if results else 0.0,
            "longest_success_streak": best,
            "scenes_started": self.scenes_started,
            "scenes_cleared": self.scenes_cleared,
        }

    def close(self) -> None:
        if self.client is not None:
            pybullet.disconnect(self.client)
            self.client = None
