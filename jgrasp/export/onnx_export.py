"""``jgrasp export``: a run's checkpoint -> ``<workdir>/export/model.onnx``, parity-gated.

::

    load checkpoint (best by validation, as make eval)
      ──► jax2onnx.to_onnx(model.apply, [B, S, S, C])
      ──► metadata_props = the contract (jgrasp.export.contract) ──► grasp_prior.npy beside it
      ──► parity gate (jgrasp.export.parity): ONNX Runtime vs JAX on random inputs and real samples
      ──► rename into place (a model that fails the gate is kept only as model.rejected.onnx)

The graph takes ``images [B, S, S, C] float32`` (NHWC, ``B`` dynamic, channels
as the contract orders them) and returns ``raw [B, P, C + 9] float32``, the head
in the :mod:`jgrasp.core.grid` layout; decoding and the rotated NMS stay on the host
(:class:`~jgrasp.export.predictor.Predictor`). Parameters are baked in as initializers.
"""

from __future__ import annotations

import dataclasses
import logging as pylogging
import os

import ml_collections
import numpy as np
import onnx
from absl import logging

from data_pipeline.formats import sources
from data_pipeline.sample import SampleError
from jgrasp.core import files
from jgrasp.eval import run as eval_run
from jgrasp.export import contract as contract_lib
from jgrasp.export import parity, trained
from jgrasp.export.predictor import Predictor
from jgrasp.model import detector
from jgrasp.ops.kernels import Kernels
from jgrasp.runtime import checkpoint

MODEL_FILE = "model.onnx"


def on_xla_kernels(run: trained.TrainedRun) -> trained.TrainedRun:
    """``run`` with its network on XLA's kernels: the function the ONNX graph is traced from."""
    # ONNX has no native custom calls. The trained network's native kernels (oneDNN, the fused
    # GroupNorm, Eq. 11) compute the same function with other rounding (tests/test_ops_*).
    return dataclasses.replace(run, model=run.model.clone(kernels=Kernels()))


def to_onnx(run: trained.TrainedRun):
    """The run's network as an ``onnx.ModelProto`` with the contract in ``metadata_props``."""
    # Lazy: jax2onnx (with onnx_ir) takes 0.5-1.7 s to import on this 2-core CPU, about a fifth of
    # everything else this module imports, and only the export itself needs it.
    import jax2onnx

    model, params, c = on_xla_kernels(run).model, run.params, run.contract

    def forward(images):
        return detector.inference_raw(model, params, images)

    # onnx_ir warns once per untyped shape constant (hundreds of lines, harmless): errors only.
    quiet = pylogging.getLogger("onnx_ir")
    level = quiet.level
    quiet.setLevel(pylogging.ERROR)
    try:
        proto = jax2onnx.to_onnx(
            forward,
            [("B", c.image_size, c.image_size, c.num_channels)],
            model_name=f"jgrasp_{c.source.get('experiment') or 'model'}",
            input_names=[contract_lib.INPUT_NAME],
            output_names=[contract_lib.OUTPUT_NAME],
            # ONNX GroupNormalization computes the variance as flax does
            # (E[x²] − E[x]²); jax2onnx's default two-pass graph differs from it by
            # that formula's rounding, enough to fail the parity gate.
            normalization_mode="prefer_native",
        )
    finally:
        quiet.setLevel(level)
    onnx.helper.set_model_props(proto, contract_lib.to_metadata(c))
    return proto


def sample_inputs(
    predictor: Predictor,
    data_cfg: ml_collections.ConfigDict,
    count: int,
) -> tuple[np.ndarray, np.ndarray] | None:
    """Up to ``count`` real observations of the experiment's data (val, else test, else train),
    preprocessed by ``predictor``: ``(images [N, S, S, C], letterboxes [N, 3])``, or ``None`` if
    the dataset cannot be read."""
    for split in ("val", "test", "train"):
        try:
            source = sources.make_source(data_cfg, split)
            n = min(count, len(source))
            if n == 0:
                continue
            inputs = [
                predictor.preprocess(s["rgb"], s["depth"], s.get("source", ""))
                for s in (source[i] for i in range(n))
            ]
        except (FileNotFoundError, SampleError, OSError) as e:
            logging.warning(
                "parity on real samples: %s split %r unusable (%s)", data_cfg.root, split, e
            )
            continue
        return (
            np.stack([image for image, _ in inputs]),
            np.stack([letterbox for _, letterbox in inputs]),
        )
    return None


def export_run(
    run: trained.TrainedRun,
    out_dir: str,
    data_cfg: ml_collections.ConfigDict | None = None,
    *,
    random_images: int = 4,
    real_images: int = 4,
    tol: float = parity.RAW_TOLERANCE,
) -> tuple[str, parity.ParityReport]:
    """Exports ``run`` into ``out_dir`` (``model.onnx`` + prior) after the parity gate passes.

    Args:
      data_cfg: ``config.data`` of the data whose samples the gate runs on (``None``: random only,
        with a warning).
      random_images, real_images: inputs of each kind; compared in batches of 2 and 1, so the
        dynamic batch dimension is exercised.
      tol: the raw-head tolerance.

    Returns ``(path of model.onnx, the parity report)``; raises :class:`parity.ParityError`.
    """
    os.makedirs(out_dir, exist_ok=True)
    final = os.path.join(out_dir, MODEL_FILE)
    tmp = os.path.join(out_dir, f".{MODEL_FILE}.tmp")
    proto = to_onnx(run)
    with open(tmp, "wb") as f:
        f.write(proto.SerializeToString())
    if run.prior is not None:
        with files.atomic_path(
            os.path.join(out_dir, contract_lib.PRIOR_FILE), suffix=".npy"
        ) as tmp_prior:
            np.save(tmp_prior, run.prior)

    # Against the function that was converted: where the run trained on native kernels their
    # rounding differs from XLA's by about the gate's tolerance (1.05e-4 seen on an AMD EPYC).
    reference = Predictor.from_trained(on_xla_kernels(run))
    candidate = Predictor.from_onnx(tmp)
    batches = {"random": _in_batches(*parity.random_inputs(run.contract, random_images))}
    real = (
        sample_inputs(reference, data_cfg, real_images)
        if data_cfg is not None and real_images
        else None
    )
    if real is not None:
        batches["samples"] = _in_batches(*real)
    else:
        logging.warning(
            "parity checked on random inputs only: no readable dataset for real samples"
        )
    try:
        report = parity.compare(reference, candidate, batches, tol)
    except parity.ParityError as e:
        rejected = os.path.join(out_dir, "model.rejected.onnx")
        os.replace(tmp, rejected)
        raise parity.ParityError(
            f"export of {run.step_dir} failed the parity gate: {e} "
            f"(the rejected model is {rejected})"
        ) from e
    os.replace(tmp, final)
    return final, report


def _in_batches(images: np.ndarray, letterboxes: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Batches of 2, 1, 2, 1, ...: the dynamic batch dimension at two sizes."""
    out, i, size = [], 0, 2
    while i < len(images):
        out.append((images[i : i + size], letterboxes[i : i + size]))
        i += size
        size = 3 - size
    return out


def export_for_config(
    config: ml_collections.ConfigDict, ckpt: str | None = None, out: str | None = None
) -> str:
    """``jgrasp export``: ``ckpt`` -> ONNX, gated by parity.

    ``ckpt`` defaults to the experiment's best checkpoint, as in ``make eval``. Writes into ``out``
    (default ``<workdir>/export``), prints the parity figures and the path.
    """
    path = ckpt or eval_run.default_checkpoint(config)
    run = trained.load_trained(path)
    # The gate's real samples: the experiment's data, read as the network takes its input.
    data_cfg = checkpoint.trained_input_config(config, run.config, run.step_dir).data
    out = out or os.path.join(config.workdir, "export")
    print(f"exporting {run.step_dir} (step {run.step}) with jax2onnx ...")
    final, report = export_run(run, out, data_cfg)
    gate = f"the larger of {parity.RAW_TOLERANCE:g} and {parity.FLOOR_FACTOR:g}x the floor"
    print(f"parity ONNX Runtime vs JAX: {report.summary()} (gate: {gate})")
    print(f"       onnx: {final}")
    if run.prior is not None:
        print(f"      prior: {os.path.join(out, contract_lib.PRIOR_FILE)}")
    return final
