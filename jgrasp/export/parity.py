"""The export gate: ONNX Runtime must give what JAX gives, on random inputs and on real samples.

Two checks per input batch:

* raw head: ``max |raw_ort − raw_jax|`` over every output value must be ≤
  ``max(tol, FLOOR_FACTOR · noise floor)`` (``tol`` default 1e-4, float32; the floor below);
* detections: after decode + rotated NMS + letterbox undo both backends must keep the
  same set: as many detections, the same classes in the same order, centres and sizes
  within 1e-2 px + 5e-4 of their value, angles within 5e-3 rad, scores within 1e-4.

Either failing raises :class:`ParityError`; the export is then not written. The JAX side runs
the network on XLA's kernels, the function the ONNX graph was traced from
(:func:`jgrasp.export.onnx_export.on_xla_kernels`), whatever kernels it trained on.

Next to the difference the report gives the float32 noise floor of the network itself: how far
the JAX output moves when every input value is moved by one unit in the last place
(``x·(1 ± 2⁻²³)``). An exact conversion differs from JAX by about that much, so a difference
near the floor means the network amplifies rounding, not that an op converted wrongly: so the raw
gate is the larger of ``tol`` and ``FLOOR_FACTOR`` floors, while a wrongly converted op moves
outputs by orders of magnitude more (the measured case: README § Results "Export parity").
"""

from __future__ import annotations

import dataclasses

import numpy as np

from jgrasp.core import geometry

RAW_TOLERANCE = 1e-4
FLOOR_FACTOR = 4.0
# What a raw difference within RAW_TOLERANCE can do to a decoded grasp: sizes are s·exp(raw), so
# they move relatively; θ = atan2 / 2 of an unnormalised vector moves more where it is short.
BOX_ATOL, BOX_RTOL, ANGLE_ATOL, SCORE_ATOL = 1e-2, 5e-4, 5e-3, 1e-4


class ParityError(RuntimeError):
    """The exported model does not reproduce the JAX model (the message says where)."""


@dataclasses.dataclass
class ParityReport:
    """Per input kind ("random", "samples"): ``max_abs_diff`` (ONNX vs JAX), ``noise_floor`` (JAX vs
    JAX on one-ulp-perturbed inputs), images compared; and the detections compared."""

    max_abs_diff: dict[str, float]
    noise_floor: dict[str, float]
    images: dict[str, int]
    detections: int

    def summary(self) -> str:
        parts = [
            f"{k}: {self.images[k]} images, max |Δraw| {v:.3g} "
            f"(float32 noise floor {self.noise_floor[k]:.2g})"
            for k, v in self.max_abs_diff.items()
        ]
        return "; ".join(parts) + f"; {self.detections} detections identical after decode + NMS"


def random_inputs(contract, count: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``(images [count, S, S, C], letterboxes [count, 3])`` in the channels' ranges.

    Every channel is uniform in [0, 1] except depth, normal and clipped to ±``depth_clip``.
    """
    rng = np.random.default_rng(seed)
    s, c = contract.image_size, contract.num_channels
    images = rng.uniform(0.0, 1.0, (count, s, s, c)).astype(np.float32)
    if "depth" in contract.channel_order:
        d = contract.channel_order.index("depth")
        images[..., d] = np.clip(
            rng.normal(0.0, 1.5, (count, s, s)), -contract.depth_clip, contract.depth_clip
        )
    return images, np.tile(np.array([1.0, 0.0, 0.0], np.float32), (count, 1))


def same_detections(a, b) -> str | None:
    """``None`` if two :class:`~jgrasp.export.predictor.Detections` are the same set, else why."""
    if len(a) != len(b):
        return f"{len(a)} vs {len(b)} detections"
    if not np.array_equal(a.cls, b.cls):
        return f"classes differ: {a.cls.tolist()} vs {b.cls.tolist()}"
    if len(a) == 0:
        return None
    box_diff = np.abs(a.grasps[:, :4] - b.grasps[:, :4])
    if (box_diff > BOX_ATOL + BOX_RTOL * np.abs(a.grasps[:, :4])).any():
        return f"boxes differ by up to {box_diff.max():.3g} px"
    dtheta = geometry.angle_difference(a.grasps[:, 4], b.grasps[:, 4]).max()
    if dtheta > ANGLE_ATOL:
        return f"angles differ by up to {dtheta:.3g} rad"
    if np.abs(a.score - b.score).max() > SCORE_ATOL:
        return f"scores differ by up to {np.abs(a.score - b.score).max():.3g}"
    return None


def compare(
    reference,
    candidate,
    batches: dict[str, list[tuple[np.ndarray, np.ndarray]]],
    tol: float = RAW_TOLERANCE,
) -> ParityReport:
    """Runs both predictors on every ``(images, letterboxes)`` batch.

    Raises :class:`ParityError` at the first batch whose output shape, raw values (by more than
    ``max(tol, FLOOR_FACTOR · the batch's noise floor)``) or decoded detections differ.

    Args:
      reference: the JAX :class:`~jgrasp.export.predictor.Predictor`.
      candidate: the ONNX Runtime one.
      batches: input kind -> batches of ``images [B, S, S, C] float32``, ``letterboxes [B, 3]``.
    """
    worst, floor, images, detections = {}, {}, {}, 0
    rng = np.random.default_rng(0)
    for kind, kind_batches in batches.items():
        worst[kind], floor[kind], images[kind] = 0.0, 0.0, 0
        for x, letterboxes in kind_batches:
            # The reference image by image (one compiled batch size), the candidate in the batch.
            raw_ref = np.concatenate([reference.infer(x[i : i + 1]) for i in range(len(x))])
            raw_new = candidate.infer(x)
            if raw_ref.shape != raw_new.shape:
                raise ParityError(
                    f"{kind} batch of {len(x)}: ONNX output {raw_new.shape}, JAX {raw_ref.shape}"
                )
            ulp = (1.0 + rng.choice([-1.0, 1.0], x[:1].shape) * 2.0**-23).astype(np.float32)
            floor[kind] = max(
                floor[kind], float(np.abs(reference.infer(x[:1] * ulp) - raw_ref[:1]).max())
            )
            diff = float(np.abs(raw_ref.astype(np.float64) - raw_new).max())
            worst[kind] = max(worst[kind], diff)
            limit = max(tol, FLOOR_FACTOR * floor[kind])
            if not diff <= limit:  # NaN fails too
                raise ParityError(
                    f"{kind} batch of {len(x)}: "
                    f"max |raw_onnx − raw_jax| = {diff:.3g} > {limit:.3g} "
                    f"(the larger of {tol:g} and {FLOOR_FACTOR:g}x the float32 noise floor of the "
                    f"JAX model on these inputs, {floor[kind]:.2g})"
                )
            for i, (d_ref, d_new) in enumerate(
                zip(
                    reference.postprocess(raw_ref, letterboxes),
                    candidate.postprocess(raw_new, letterboxes),
                    strict=True,
                )
            ):
                why = same_detections(d_ref, d_new)
                if why:
                    raise ParityError(
                        f"{kind} image {images[kind] + i}: "
                        f"detections differ after decode + NMS ({why})"
                    )
                detections += len(d_ref)
            images[kind] += len(x)
    return ParityReport(worst, floor, images, detections)
