"""``jgrasp predict`` and the Predictor: both backends on files, folders and a split; bad input.

The network is the ``tiny`` one with the paper modules off (a small graph: the
ops are test_export's business; here it is the predictor around them).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import cv2
import numpy as np
import onnx
import pytest
import tifffile

from data_pipeline.sample import SampleError
from jgrasp.export import contract as contract_lib
from jgrasp.export import inputs, onnx_export, parity, predict, trained
from jgrasp.export.predictor import Predictor
from tests.helpers import export_standin, train_data

pytestmark = pytest.mark.xdist_group("predict")


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
    return str(tmp_path_factory.mktemp("predict"))


@pytest.fixture(scope="module")
def run(scratch):
    """``(config, onnx path)`` of an exported depth ("full") tiny run."""
    data = train_data.write_dataset(os.path.join(scratch, "data"), size=64)
    config = export_standin.tiny_config(data, os.path.join(scratch, "runs", "tiny"), modules=False)
    export_standin.write_checkpoint(config)
    path, _ = onnx_export.export_run(
        trained.load_trained(config.workdir), os.path.join(config.workdir, "export"), config.data
    )
    return config, path


@pytest.fixture(scope="module")
def images(scratch):
    """A folder: a.png + a_depth.png (16-bit mm), b.jpg + b.npy (metres),
    c_rgb.png + c_depth.tiff (float m), all of other sizes than the network input, and a grey
    image elsewhere."""
    folder = os.path.join(scratch, "images")
    os.makedirs(folder)
    rng = np.random.default_rng(1)

    def scene(h, w):
        rgb = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
        depth = rng.uniform(0.5, 0.7, (h, w)).astype(np.float32)
        depth[:5, :5] = 0.0  # a hole
        return rgb, depth

    rgb, depth = scene(48, 80)
    cv2.imwrite(os.path.join(folder, "a.png"), rgb[..., ::-1])
    cv2.imwrite(os.path.join(folder, "a_depth.png"), np.round(depth * 1000).astype(np.uint16))
    rgb, depth = scene(96, 64)
    cv2.imwrite(os.path.join(folder, "b.jpg"), rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 100])
    np.save(os.path.join(folder, "b.npy"), depth)
    rgb, depth = scene(64, 64)
    cv2.imwrite(os.path.join(folder, "c_rgb.png"), rgb[..., ::-1])
    tifffile.imwrite(os.path.join(folder, "c_depth.tiff"), depth)
    return folder


def _same(a: dict, b: dict):
    assert a.keys() == b.keys()
    for key in a:
        assert [d["cls"] for d in a[key]] == [d["cls"] for d in b[key]], key
        for da, db in zip(a[key], b[key], strict=True):
            for f in ("cx", "cy", "w", "h", "theta", "score"):
                assert da[f] == pytest.approx(db[f], rel=1e-3, abs=1e-2), (key, f)


def test_folder_gives_the_same_detections_with_onnx_and_checkpoint(run, images, tmp_path):
    config, path = run
    by_onnx = predict.predict_for_config(
        config, input_path=images, onnx_path=path, out=str(tmp_path / "onnx")
    )
    by_ckpt = predict.predict_for_config(
        config, input_path=images, out=str(tmp_path / "ckpt")
    )  # best ckpt
    a, b = json.load(open(by_onnx["json"])), json.load(open(by_ckpt["json"]))
    assert sorted(a) == ["a", "b", "c_rgb"]  # depth files are not images
    assert sum(len(v) for v in a.values()) > 0
    _same(a, b)
    det = a["b"][0]
    assert set(det) == {"cx", "cy", "w", "h", "theta", "cls", "class_name", "score"}
    assert det["class_name"] == config_class_names(config)[det["cls"]]
    # Drawn on the original image, at its size.
    drawn = cv2.imread(str(tmp_path / "onnx" / "b.png"))
    assert drawn.shape == (96, 64, 3)
    assert not np.array_equal(drawn, cv2.imread(os.path.join(images, "b.jpg")))


def config_class_names(config):
    return contract_lib.class_names_for(int(config.data.num_classes))


def test_detections_are_in_original_pixels(run, images):
    # The same scene letterboxed from two sizes gives the same grasps, scaled.
    _, path = run
    predictor = Predictor.from_onnx(path)
    obs = inputs.read_observation(os.path.join(images, "c_rgb.png"))
    assert obs.depth_source.endswith("c_depth.tiff")
    small = predictor.predict(obs.rgb, obs.depth)
    big = predictor.predict(
        cv2.resize(obs.rgb, (128, 128), interpolation=cv2.INTER_NEAREST),
        cv2.resize(obs.depth, (128, 128), interpolation=cv2.INTER_NEAREST),
    )
    assert len(small) > 0
    top = small.grasps[0]
    # The input is resampled from another image, so expect only nearby detections: check the best.
    assert np.abs(big.grasps[:, :2] / 2 - top[:2]).sum(axis=1).min() < 2.0


def test_batch_equals_one_by_one(run, images):
    _, path = run
    predictor = Predictor.from_onnx(path)
    obs = [inputs.read_observation(os.path.join(images, n)) for n in ("a.png", "b.jpg")]
    batch = predictor.predict_batch([o.rgb for o in obs], [o.depth for o in obs])
    for o, d in zip(obs, batch, strict=True):
        single = predictor.predict(o.rgb, o.depth)
        assert len(single) > 0
        # The export gate's definition of the same detections (batched float32 sums round
        # differently: measured up to 2e-3 px on these images).
        assert parity.same_detections(d, single) is None


def test_dataset_split(run, tmp_path):
    config, path = run
    out = predict.predict_for_config(
        config, input_path=config.data.root, onnx_path=path, split="val", out=str(tmp_path / "val")
    )
    assert sorted(json.load(open(out["json"]))) == ["val0", "val1"]


def test_rgb_model_needs_no_depth(scratch, images, tmp_path):
    config = export_standin.tiny_config(
        os.path.join(scratch, "data"), os.path.join(scratch, "runs", "rgb"), modules=False
    )
    config.data.channels = "rgb"
    export_standin.write_checkpoint(config)
    predictor = Predictor.from_checkpoint(config.workdir)
    assert predictor.prior is None and not predictor.contract.needs_depth
    lonely = tmp_path / "lonely.png"
    shutil.copy(os.path.join(images, "a.png"), lonely)
    out = predict.predict_folder(predictor, str(lonely), str(tmp_path / "out"))
    assert list(json.load(open(out["json"]))) == ["lonely"]


def test_image_without_depth_for_a_depth_model(run, images, tmp_path):
    config, path = run
    lonely = tmp_path / "lonely.png"
    shutil.copy(os.path.join(images, "a.png"), lonely)
    with pytest.raises(SampleError, match=r"lonely\.png: no depth.*channels='full'"):
        predict.predict_for_config(
            config, input_path=str(lonely), onnx_path=path, out=str(tmp_path / "o")
        )


def test_wrong_channel_count_names_the_file(run, tmp_path):
    _, path = run
    grey = tmp_path / "grey.png"
    cv2.imwrite(str(grey), np.zeros((32, 32), np.uint8))
    np.save(tmp_path / "grey.npy", np.full((32, 32), 0.6, np.float32))
    with pytest.raises(SampleError, match=r"grey\.png: expected a 3-channel colour image, got 1"):
        predict.predict_folder(Predictor.from_onnx(path), str(grey), str(tmp_path / "o"))
    with pytest.raises(
        SampleError, match=r"cam0: expected an RGB image \[H, W, 3\], got 4 channel"
    ):
        Predictor.from_onnx(path).predict(
            np.zeros((32, 32, 4), np.uint8), np.ones((32, 32)), name="cam0"
        )


def test_depth_of_another_size_names_both_files(tmp_path):
    cv2.imwrite(str(tmp_path / "x.png"), np.zeros((32, 32, 3), np.uint8))
    np.save(tmp_path / "x.npy", np.ones((16, 32), np.float32))
    with pytest.raises(SampleError, match=r"x\.npy: depth is \(16, 32\), its image .*x\.png"):
        inputs.read_observation(str(tmp_path / "x.png"))


def test_onnx_without_contract_metadata(run, tmp_path):
    _, path = run
    model = onnx.load(path)
    del model.metadata_props[:]
    bare = tmp_path / "bare.onnx"
    onnx.save(model, str(bare))
    with pytest.raises(
        contract_lib.ContractError, match=r"bare\.onnx: has no jgrasp contract metadata"
    ):
        Predictor.from_onnx(str(bare))
    with pytest.raises(contract_lib.ContractError, match=r"not a readable ONNX model"):
        (tmp_path / "junk.onnx").write_bytes(b"not onnx")
        Predictor.from_onnx(str(tmp_path / "junk.onnx"))


def test_onnx_of_another_input_size(run, tmp_path):
    config, path = run
    with pytest.raises(contract_lib.ContractError, match=r"exported for 64 px inputs, but 320 px"):
        Predictor.from_onnx(path, image_size=320)
    config = config.copy_and_resolve_references()
    config.data.image_size = 96
    with pytest.raises(contract_lib.ContractError, match="exported for 64 px"):
        predict.make_predictor(config, None, path)
    # Metadata that disagrees with the graph's own input shape.
    model = onnx.load(path)
    for p in model.metadata_props:
        if p.key == "jgrasp.image_size":
            p.value = "96"
    shutil.copy(
        os.path.join(os.path.dirname(path), "grasp_prior.npy"), tmp_path / "grasp_prior.npy"
    )
    onnx.save(model, str(tmp_path / "lying.onnx"))
    with pytest.raises(
        contract_lib.ContractError,
        match=r"graph input images is \['B', 64, 64, 6\].*\[B, 96, 96, 6\]",
    ):
        Predictor.from_onnx(str(tmp_path / "lying.onnx"))


def test_onnx_of_the_head_before_object_centres_is_refused(run, tmp_path):
    # Contract version 1 files output C + 7 channels; decoding them as C + 9 would read two class
    # logits as object-centre offsets.
    _, path = run
    model = onnx.load(path)
    for p in model.metadata_props:
        if p.key == "jgrasp.contract_version":
            assert p.value == str(contract_lib.CONTRACT_VERSION) == "2"
            p.value = "1"
    onnx.save(model, str(tmp_path / "old.onnx"))
    with pytest.raises(
        contract_lib.ContractError, match=r"old\.onnx: contract version 1, this jgrasp reads 2"
    ):
        Predictor.from_onnx(str(tmp_path / "old.onnx"))


def test_missing_checkpoint_or_model(run, tmp_path):
    config, _ = run
    with pytest.raises(FileNotFoundError, match=r"nowhere: no such checkpoint or run directory"):
        Predictor.from_checkpoint(str(tmp_path / "nowhere"))
    with pytest.raises(FileNotFoundError, match=r"absent\.onnx: no such ONNX file"):
        Predictor.from_onnx(str(tmp_path / "absent.onnx"))
    empty = config.copy_and_resolve_references()
    empty.workdir = str(tmp_path / "untrained")
    with pytest.raises(FileNotFoundError, match="make train EXP=tiny"):
        predict.make_predictor(empty, None, None)
    with pytest.raises(FileNotFoundError, match=r"missing\.png: no such image or folder"):
        list(inputs.observations(str(tmp_path / "missing.png"), want_depth=True))


def test_cli_export_and_predict_report_a_missing_checkpoint_in_one_line(tmp_path):
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    for command in ("export", "predict"):
        out = subprocess.run(
            [
                sys.executable,
                "-m",
                "jgrasp.app.cli",
                command,
                "--config=experiments/tiny.py",
                f"--config.workdir={tmp_path / 'run'}",
                f"--input={tmp_path / 'x.png'}",
            ],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert out.returncode != 0, command
        assert "no checkpoint under" in out.stderr and "make train EXP=tiny" in out.stderr, (
            out.stderr
        )
        assert "Traceback" not in out.stderr


def test_mirroring_at_test_time_gives_what_evaluation_gives_on_both_backends(run, images):
    """With ``flip_tta`` in the decode settings, the ONNX and the JAX predictor give the
    detections of evaluation's own path (``eval.run.make_predict_fn`` with ``eval.flip_tta``,
    ``eval.run.postprocess``), and others than without it."""
    import dataclasses

    import jax

    from data_pipeline import augment
    from jgrasp.eval import run as eval_run

    config, path = run
    loaded = trained.load_trained(config.workdir)
    obs = inputs.read_observation(os.path.join(images, "b.jpg"))

    def flipping(p):
        decode = {**p.contract.decode, "flip_tta": True}
        return Predictor(dataclasses.replace(p.contract, decode=decode), p.backend, p.prior, p.name)

    onnx_flip = flipping(Predictor.from_onnx(path))
    jax_flip = flipping(Predictor.from_trained(loaded))
    image, letterbox = onnx_flip.preprocess(obs.rgb, obs.depth)
    assert (
        onnx_flip.infer(image[None]).shape[-1]
        == 2 * Predictor.from_onnx(path).infer(image[None]).shape[-1]
    )
    eval_cfg = onnx_flip.contract.eval_config()
    predict = eval_run.make_predict_fn(
        loaded.model, eval_cfg, onnx_flip.contract.image_size, onnx_flip.contract.num_classes
    )
    out = jax.device_get(predict(loaded.params, image[None]))
    want = eval_run.postprocess(
        out["grasps"][0], out["cls"][0], out["score"][0], eval_cfg, out["object_centre"][0]
    )
    want_grasps = augment.unletterbox_grasps(want["grasps"], letterbox)
    plain = Predictor.from_onnx(path).predict(obs.rgb, obs.depth)
    for predictor in (onnx_flip, jax_flip):
        got = predictor.predict(obs.rgb, obs.depth)
        assert len(got) == len(want["score"]) > 0
        np.testing.assert_array_equal(got.cls, want["cls"])
        np.testing.assert_allclose(got.grasps, want_grasps, rtol=1e-3, atol=1e-2)
        np.testing.assert_allclose(got.score, want["score"], rtol=1e-3, atol=1e-4)
        assert parity.same_detections(got, plain) is not None  # the mirror image counted
