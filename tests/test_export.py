"""jax2onnx export of the ``tiny`` detector (every paper module on) and its parity gate.

The export test is also the op test: a model op jax2onnx cannot convert raises
in ``to_onnx`` and fails it, and one it converts wrongly fails the gate.
"""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import onnx
import pytest

from data_pipeline.formats import native
from jgrasp.export import contract as contract_lib
from jgrasp.export import onnx_export, parity, trained
from jgrasp.export.predictor import Predictor
from tests.helpers import export_standin, train_data

pytestmark = pytest.mark.xdist_group("export")


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
    return str(tmp_path_factory.mktemp("export"))


@pytest.fixture(scope="module")
def exported(scratch):
    """``(config, onnx path, printed output)`` of ``jgrasp export`` on a tiny run."""
    import contextlib
    import io

    data = train_data.write_dataset(os.path.join(scratch, "data"), size=64)
    config = export_standin.tiny_config(data, os.path.join(scratch, "runs", "tiny"))
    export_standin.write_checkpoint(config, step=2)
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        path = onnx_export.export_for_config(config)
    return config, path, printed.getvalue()


def test_export_writes_a_parity_checked_model_with_dynamic_batch(exported):
    config, path, printed = exported
    assert path == os.path.join(config.workdir, "export", "model.onnx") and os.path.isfile(path)
    assert not os.path.exists(os.path.join(config.workdir, "export", "model.rejected.onnx"))
    # The gate ran on both kinds of input and says so with its figures.
    line = next(ln for ln in printed.splitlines() if ln.startswith("parity"))
    diffs = [float(x.split(" ")[0]) for x in line.split("max |Δraw| ")[1:]]
    floors = [float(x.split(")")[0]) for x in line.split("noise floor ")[1:]]
    assert "random: 4 images" in line and "samples: 2 images" in line and len(diffs) == 2
    for d, f in zip(diffs, floors, strict=True):
        assert 0 <= d <= max(1e-4, parity.FLOOR_FACTOR * f)
    # A batch size the gate did not use, against JAX directly.
    model = onnx.load(path)
    dims = model.graph.input[0].type.tensor_type.shape.dim
    assert dims[0].dim_param and [d.dim_value for d in dims[1:]] == [64, 64, 6]
    ort_predictor, jax_predictor = (
        Predictor.from_onnx(path),
        Predictor.from_checkpoint(config.workdir),
    )
    images, letterboxes = parity.random_inputs(ort_predictor.contract, 3, seed=7)
    report = parity.compare(jax_predictor, ort_predictor, {"random": [(images, letterboxes)]})
    floor = report.noise_floor["random"]
    assert report.max_abs_diff["random"] <= max(1e-4, parity.FLOOR_FACTOR * floor) < 1e-3
    assert report.detections > 0  # the detection check compared something


def test_metadata_carries_the_contract_and_the_prior_travels(exported):
    config, path, _ = exported
    props = {p.key: p.value for p in onnx.load(path).metadata_props}
    assert props["jgrasp.image_size"] == "64"
    assert props["jgrasp.channels"] == "full"
    assert props["jgrasp.channel_order"] == "r,g,b,depth,edge,prior"
    norm = json.loads(props["jgrasp.normalisation"])
    assert (norm["depth_scale_m"], norm["depth_clip"], norm["pad_value"]) == (0.1, 5.0, 0.0)
    assert json.loads(props["jgrasp.class_names"]) == [
        "shaft",
        "plate",
        "bracket",
        "block",
        "irregular",
    ]
    assert props["jgrasp.strides"] == "8,16,32"
    assert props["jgrasp.angle_encoding"] == "sin2theta_cos2theta"
    assert props["jgrasp.checkpoint_step"] == "2"
    assert props["jgrasp.experiment"] == "tiny"
    assert props["jgrasp.jgrasp_version"] and props["jgrasp.git_commit"]
    assert json.loads(props["jgrasp.decode"])["nms_iou"] == config.eval.nms_iou
    assert json.loads(props["jgrasp.decode"])["vote_iou"] == config.eval.vote_iou
    assert json.loads(props["jgrasp.decode"])["group_radius"] == config.eval.group_radius
    # The prior the network trained with: written to the run at train time, copied beside the model.
    data_prior = np.load(os.path.join(config.data.root, "grasp_prior.npy"))
    run_prior = np.load(os.path.join(config.workdir, native.GRASP_PRIOR_FILE))
    side = np.load(os.path.join(os.path.dirname(path), props["jgrasp.prior_file"]))
    np.testing.assert_array_equal(run_prior, data_prior)
    np.testing.assert_array_equal(side, data_prior)
    assert props["jgrasp.prior_sha256"] == contract_lib.prior_digest(data_prior)
    # Parsing gives back what the checkpoint's config gives.
    parsed = contract_lib.from_metadata(props, path)
    assert parsed == trained.load_trained(config.workdir).contract
    # A model exported before box voting existed has no vote_iou: it loads, and does not vote.
    decode = json.loads(props["jgrasp.decode"])
    del decode["vote_iou"]
    old = contract_lib.from_metadata({**props, "jgrasp.decode": json.dumps(decode)}, path)
    assert old.eval_config().vote_iou == 0.0 and old.eval_config().nms_iou == config.eval.nms_iou


def test_predictor_uses_the_exported_prior_not_the_data_folder(exported, tmp_path):
    config, path, _ = exported
    moved = tmp_path / "moved"
    shutil.copytree(os.path.dirname(path), moved)
    predictor = Predictor.from_onnx(str(moved / "model.onnx"))
    np.testing.assert_array_equal(
        predictor.prior, np.load(os.path.join(config.data.root, "grasp_prior.npy"))
    )
    np.save(moved / "grasp_prior.npy", np.ones((64, 64), np.float32))
    with pytest.raises(contract_lib.ContractError, match="does not match the digest"):
        Predictor.from_onnx(str(moved / "model.onnx"))
    os.remove(moved / "grasp_prior.npy")
    with pytest.raises(contract_lib.ContractError, match="grasp-prior file .* is missing"):
        Predictor.from_onnx(str(moved / "model.onnx"))


class _Shifted:
    """A backend adding ``delta`` to chosen raw channels of another (a model exported wrongly)."""

    name = "shifted"

    def __init__(self, backend, delta: float, channels=slice(None)):
        self.backend, self.delta, self.channels = backend, delta, channels

    def __call__(self, images):
        raw = np.array(self.backend(images))
        raw[..., self.channels] += self.delta
        return raw


def test_gate_fails_past_the_tolerance_and_on_other_detections(exported):
    config, path, _ = exported
    reference = Predictor.from_checkpoint(config.workdir)
    good = Predictor.from_onnx(path)
    batches = {"random": [parity.random_inputs(good.contract, 2, seed=3)]}
    report = parity.compare(reference, good, batches)
    limit = max(1e-4, parity.FLOOR_FACTOR * report.noise_floor["random"])
    assert report.max_abs_diff["random"] <= limit < 1e-3
    off = Predictor(good.contract, _Shifted(good.backend, 1e-3), good.prior)
    with pytest.raises(
        parity.ParityError,
        match=r"max \|raw_onnx − raw_jax\| = 0.001\d* > 0.000\d+ \(the larger of",
    ):
        parity.compare(reference, off, batches)
    # Within the raw tolerance everywhere but the angle channels turned a quarter: other detections.
    c = good.contract.num_classes
    swapped = Predictor(good.contract, _Swapped(good.backend, c), good.prior)
    with pytest.raises(parity.ParityError, match="detections differ"):
        parity.compare(reference, swapped, batches, tol=1e9)


class _Swapped:
    """A backend whose (sin 2θ, cos 2θ) channels are swapped (a wrong output layout)."""

    name = "swapped"

    def __init__(self, backend, num_classes: int):
        self.backend, self.c = backend, num_classes

    def __call__(self, images):
        raw = np.array(self.backend(images))
        raw[..., [self.c + 5, self.c + 6]] = raw[..., [self.c + 6, self.c + 5]]
        return raw


def test_failed_gate_writes_no_model(exported, tmp_path, monkeypatch):
    config, path, _ = exported
    proto = onnx.load(path)
    weights = max(proto.graph.initializer, key=lambda t: np.prod(t.dims))
    array = onnx.numpy_helper.to_array(weights) + np.float32(0.05)
    weights.CopyFrom(onnx.numpy_helper.from_array(array.astype(np.float32), weights.name))
    monkeypatch.setattr(onnx_export, "to_onnx", lambda run: proto)
    out = tmp_path / "export"
    with pytest.raises(parity.ParityError, match="failed the parity gate"):
        onnx_export.export_run(
            trained.load_trained(config.workdir), str(out), None, random_images=2
        )
    assert not (out / "model.onnx").exists() and (out / "model.rejected.onnx").exists()


def test_eq12_with_per_location_weights_converts_to_onnx(tmp_path):
    """``model.rotation_weights = "spatial"`` (the K rotated kernels as one wide convolution and
    a per-location weighted sum) converts, and ONNX Runtime computes the JAX network's raw output
    on two batch sizes. Raw values, not the gate: random parameters give near-tied scores that
    NMS may order either way (seed 0's detections came out with two neighbours swapped)."""
    import onnxruntime as ort

    from jgrasp.model import detector

    data = train_data.write_dataset(os.path.join(tmp_path, "data"), size=64)
    config = export_standin.tiny_config(data, os.path.join(tmp_path, "runs", "spatial"))
    config.model.rotation_weights = "spatial"
    export_standin.write_checkpoint(config, step=2)
    run = trained.load_trained(config.workdir)
    assert "omega" in run.params["rotation0"]
    session = ort.InferenceSession(onnx_export.to_onnx(run).SerializeToString())
    xla = onnx_export.on_xla_kernels(run)
    rng = np.random.default_rng(0)
    for batch in (1, 3):
        c = run.contract
        x = rng.uniform(0, 1, (batch, c.image_size, c.image_size, c.num_channels))
        x = x.astype(np.float32)
        got = session.run(None, {contract_lib.INPUT_NAME: x})[0]
        want = np.asarray(detector.inference_raw(xla.model, xla.params, x))
        # Relative as well: random parameters' raw outputs reach ~2, where float32's other
        # summation order alone moves the last digits (1.1e-4 at 1.92 for this model).
        np.testing.assert_allclose(got, want, atol=parity.RAW_TOLERANCE, rtol=1e-4)
