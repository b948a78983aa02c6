"""The evaluation driver end to end on the real grain pipeline over in-memory samples.

* an *oracle* predictor (raw logits built from the batch's own encoded targets)
  must score mAP@0.5 = 1 through decode, NMS, letterbox undo and matching;
* a randomly initialised stand-in network (the detector's output contract) runs through the
  jitted forward + decode, host NMS and the report, two checkpoints side by side.
"""

import copy
import json
import os

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from data_pipeline import config as data_config
from data_pipeline import pipeline
from data_pipeline.sample import SampleError
from data_pipeline.synth.rectangles import synthetic_samples
from jgrasp.core import grid
from jgrasp.core.errors import ConfigError
from jgrasp.eval import config as eval_config
from jgrasp.eval import decode, metrics, report, run
from tests.test_eval_decode import raw_from_targets

SIZE, C = 64, 5


def make_config(tmp_path):
    c = ml_collections.ConfigDict(
        {"name": "tiny", "seed": 0, "workdir": str(tmp_path / "runs" / "tiny")}
    )
    c.data = data_config.default()
    c.data.root = "/nonexistent-dataset"
    c.data.image_size = SIZE
    c.data.batch_size = 4
    c.data.max_grasps = 8
    c.data.channels = "rgb"
    c.eval = eval_config.default()
    c.eval.top_k = 64
    c.eval.num_overlays = 2
    c.eval.sim_num_scenes = 3
    c.eval.table2_splits = ("val", "test")
    return c


@pytest.fixture(scope="module")
def splits():
    test = synthetic_samples(6, 48, 64, seed=3)
    for k, s in enumerate(test):
        if k % 2 == 0:
            s["scene_spec"] = json.dumps({"scene": k})
    return {"val": synthetic_samples(5, 48, 64, seed=2), "test": test}


def fake_execute(spec, grasp, depth, K, T):
    ok = json.loads(spec)["scene"] == 0
    return {"success": ok, "reason": "ok" if ok else "slip"}


def test_oracle_predictions_score_perfect_map(tmp_path, splits):
    cfg = make_config(tmp_path)
    cfg.eval.table2_splits = ("test",)
    cfg.eval.threshold_split = "test"
    # The oracle reads the targets of the batch whose images it is given (same fixed eval order).
    truth = pipeline.make_iterator(cfg, "test", train=False, source=splits["test"])

    def oracle(params, images):
        batch = next(truth)
        np.testing.assert_array_equal(batch["image"], images)
        t = batch["targets"]
        raw = np.stack(
            [
                raw_from_targets({k: t[k][b] for k in ("obj", "cls", "box", "angle")})
                for b in range(len(images))
            ]
        )
        return decode.decode(raw, image_size=SIZE, num_classes=C, top_k=cfg.eval.top_k)

    out = run.evaluate_params(
        cfg,
        oracle,
        None,
        name="oracle",
        ckpt="-",
        source_fn=splits.__getitem__,
        execute=fake_execute,
    )
    test = out["splits"]["test"]
    assert test["num_images"] == 6
    assert test["num_gt"] == sum(len(s["grasps"]) for s in splits["test"])
    # Object-level matching (the default); these samples label one grasp per object.
    assert test["match"] == "object"
    assert test["num_targets"] == sum(len(np.unique(s["grasp_object"])) for s in splits["test"])
    assert test["map50"] == pytest.approx(1.0)
    assert test["rectangle"]["top1"] == 1.0
    assert test["table2"]["recall"] == pytest.approx(1.0) and test["table2"][
        "accuracy"
    ] == pytest.approx(1.0)
    # Errors are measured in original pixels: letterbox undone, so a perfect fit has ~0 error.
    assert (
        test["overall_errors"]["centre_error_px"] < 1e-3 and test["overall_errors"]["iou"] > 0.999
    )
    assert out["sim"]["num_scenes"] == 3 and out["sim"]["top1"] == pytest.approx(1 / 3)


def test_results_carry_each_grasps_object(tmp_path, splits):
    # All grasps of an image relabelled as alternatives of its object 0: the results must say so,
    # and the oracle (one detection per labelled grasp) then finds each image's one target once.
    cfg = make_config(tmp_path)
    samples = copy.deepcopy(splits["test"])
    for s in samples:
        s["grasp_object"] = np.zeros(len(s["grasps"]), np.int32)
        s["grasp_class"] = np.full(
            len(s["grasps"]), s["object_class"][0], np.int32
        )  # an object has one class
    truth = pipeline.make_iterator(cfg, "test", train=False, source=samples)

    def oracle(params, images):
        t = next(truth)["targets"]
        raw = np.stack(
            [
                raw_from_targets({k: t[k][b] for k in ("obj", "cls", "box", "angle")})
                for b in range(len(images))
            ]
        )
        return decode.decode(raw, image_size=SIZE, num_classes=C, top_k=cfg.eval.top_k)

    results, _, skipped = run.collect_results(cfg, "test", oracle, None, samples)
    assert skipped == []
    assert [r["gt_object"].tolist() for r in results] == [[0] * len(s["grasps"]) for s in samples]
    t2 = metrics.detection_scores(results, 0.0)
    assert (t2["tp"], t2["fn"]) == (len(samples), 0)


class StandInDetector(nn.Module):
    """A one-conv-per-level network with the detector's output contract.

    The real one takes ~20 s to compile."""

    @nn.compact
    def __call__(self, images):
        outs = []
        for s in grid.STRIDES:
            y = nn.avg_pool(images, (s, s), (s, s))
            y = nn.Conv(grid.num_channels(C), (1, 1), bias_init=nn.initializers.constant(0.5))(y)
            outs.append(y.reshape(y.shape[0], -1, y.shape[-1]))
        return jnp.concatenate(outs, axis=1), {"attention": None}


def test_jitted_forward_end_to_end_report(tmp_path, splits):
    cfg = make_config(tmp_path)
    model = StandInDetector()
    params = model.init(jax.random.key(0), np.zeros((1, SIZE, SIZE, 3), np.float32))["params"]
    predict = run.make_predict_fn(model, cfg.eval, SIZE, C)
    out = run.evaluate_params(
        cfg,
        predict,
        params,
        name="random",
        ckpt="-",
        source_fn=splits.__getitem__,
        execute=fake_execute,
    )
    assert list(out["splits"]) == ["val", "test"]
    assert (
        sum(len(r) for r in [o["pred"] for o in out["overlays"]]) > 0
    )  # NMS had candidates to work on
    assert len(out["overlays"]) == 2 and out["overlays"][0]["image"].shape == (SIZE, SIZE, 3)
    # Overlays are the lowest-visibility scenes, hardest first.
    vis = [float(t["title"].split("vis ")[1]) for t in out["overlays"]]
    assert vis == sorted(vis)
    paths = report.write_report(
        [out, copy.deepcopy(out)], str(tmp_path / "eval"), ("a", "b", "c", "d", "e")
    )
    assert all(os.path.getsize(p) > 0 for p in paths.values())


def test_evaluate_for_config_writes_report_for_checkpoints(tmp_path, splits, monkeypatch, capsys):
    from jgrasp.model import detector
    from jgrasp.runtime import checkpoint

    cfg = make_config(tmp_path)
    cfg.data.channels = "full"  # the checkpoints were trained on "rgb": eval must follow them
    cfg.eval.sim_num_scenes = 0
    model = StandInDetector()
    params = model.init(jax.random.key(0), np.zeros((1, SIZE, SIZE, 3), np.float32))["params"]
    trained = copy.deepcopy(cfg)
    trained.data.channels = "rgb"
    cfg.data.image_size = 2 * SIZE  # ... and their input size, not the config's
    trained.model = ml_collections.ConfigDict({"stand_in": True})
    seen = []
    monkeypatch.setattr(
        checkpoint, "load_params", lambda path: (seen.append(path) or params, trained)
    )
    monkeypatch.setattr(detector, "build_model", lambda model_cfg, num_classes: model)
    monkeypatch.setattr(
        run,
        "_default_source_fn",
        lambda config: (
            seen.append(f"{config.data.channels}@{config.data.image_size}") or splits.__getitem__
        ),
    )
    a, b = (tmp_path / "runs" / n / "ckpt" / "100" for n in ("a", "b"))
    a.mkdir(parents=True)
    b.mkdir(parents=True)
    paths = run.evaluate_for_config(cfg, ckpt=str(a), compare=[str(b)], out=str(tmp_path / "out"))
    # The eval split is checked first, then both checkpoints load before either is evaluated.
    assert seen == ["full@128", str(a), str(b), "rgb@64", "rgb@64"]
    blob = json.load(open(paths["metrics"]))
    assert [r["name"] for r in blob["runs"]] == ["a@100", "b@100"]
    out = capsys.readouterr().out
    assert str(tmp_path / "out" / "report.md") in out
    assert (
        f"note: {a} was trained with data.image_size=64 (config: 128), "
        "data.channels='rgb' (config: 'full'); "
        "using the checkpoint's values"
    ) in out
    with pytest.raises(FileNotFoundError, match="does not exist"):
        run.evaluate_for_config(cfg, ckpt=str(tmp_path / "nope"))
    # Found before any checkpoint is loaded or evaluated: a missing --compare, an empty eval split.
    seen.clear()
    with pytest.raises(FileNotFoundError, match=r"checkpoint .*nope does not exist"):
        run.evaluate_for_config(cfg, ckpt=str(a), compare=[str(tmp_path / "nope")])
    assert seen == []
    monkeypatch.setattr(
        run, "_default_source_fn", lambda config: {"test": [], "val": splits["val"]}.__getitem__
    )
    with pytest.raises(SampleError, match=r"split 'test' \(config.eval.split\) is empty"):
        run.evaluate_for_config(cfg, ckpt=str(a))
    assert seen == []
    # The class count is the checkpoint's: a config for other classes is an error, not a silent 0 %.
    cfg.data.num_classes = 3
    with pytest.raises(
        ConfigError, match=r"trained for 5 classes, but config.data.num_classes = 3"
    ):
        run.eval_data_config(cfg, trained, str(a))


class _OneBadSample:
    """A split whose sample 2 cannot be read."""

    def __init__(self, samples):
        self.samples = samples

    def __len__(self):
        return len(self.samples)

    def __getitem__(self, i):
        if i == 2:
            raise SampleError(
                "/data/img2.png: cannot decode the image (corrupt, truncated or not an image file)"
            )
        return self.samples[i]


def test_skipped_samples_are_counted_in_the_report(tmp_path, splits):
    cfg = make_config(tmp_path)
    cfg.data.bad_sample = "skip"
    cfg.eval.sim_num_scenes = 0
    model = StandInDetector()
    params = model.init(jax.random.key(0), np.zeros((1, SIZE, SIZE, 3), np.float32))["params"]
    predict = run.make_predict_fn(model, cfg.eval, SIZE, C)
    out = run.evaluate_params(
        cfg,
        predict,
        params,
        name="random",
        ckpt="-",
        source_fn=lambda split: _OneBadSample(splits[split]),
    )
    assert out["splits"]["test"]["num_images"] == len(splits["test"]) - 1
    assert out["skipped"]["test"] == [
        {
            "index": 2,
            "reason": "/data/img2.png: cannot decode the image (corrupt, "
            "truncated or not an image file)",
        }
    ]
    text = report.markdown_report([out], ("a", "b", "c", "d", "e"), {})
    assert (
        "**Skipped samples** (`random`, test split): 1 images could not be used "
        "(`config.data.bad_sample='skip'`) and are not scored: #2: /data/img2.png: cannot decode"
    ) in text
    assert report.summary_json([out])["runs"][0]["skipped"]["test"][0]["index"] == 2


def test_mirroring_at_test_time_sees_an_image_and_its_mirror_image_alike():
    """With ``eval.flip_tta`` the candidates of a mirrored image are those of the image, mirrored:
    the same network sees the same two inputs, in the other order. Without it they are not."""
    model = StandInDetector()
    params = model.init(jax.random.key(0), np.zeros((1, SIZE, SIZE, 3), np.float32))["params"]
    params = jax.tree.map(lambda p: p + 0.3 * jax.random.normal(jax.random.key(1), p.shape), params)
    image = np.random.default_rng(0).uniform(0, 1, (1, SIZE, SIZE, 3)).astype(np.float32)
    mirror = np.ascontiguousarray(image[:, :, ::-1])
    cfg = eval_config.default()
    cfg.top_k = 20

    def as_set(out):
        g = np.asarray(out["grasps"])[0]
        s = np.asarray(out["score"])[0]
        order = np.lexsort((g[:, 1], g[:, 0], s))
        return s[order], g[order]

    plain = run.make_predict_fn(model, cfg, SIZE, C)
    s1, g1 = as_set(decode.unmirror(plain(params, mirror), SIZE))
    s0, g0 = as_set(plain(params, image))
    assert not np.allclose(g0, g1, atol=1e-3)  # the stand-in is not mirror-symmetric
    cfg.flip_tta = True
    flipped = run.make_predict_fn(model, cfg, SIZE, C)
    out = flipped(params, image)
    assert np.asarray(out["score"]).shape == (1, 40)
    assert np.all(np.diff(np.asarray(out["score"])[0]) <= 0)
    s0, g0 = as_set(out)
    s1, g1 = as_set(decode.unmirror(flipped(params, mirror), SIZE))
    np.testing.assert_allclose(s0, s1, atol=1e-6)
    np.testing.assert_allclose(g0, g1, atol=1e-3)
