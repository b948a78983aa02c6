"""``jgrasp eval``: checkpoint(s) -> predictions on a split -> metrics -> report.

Per checkpoint::

    load_params (runtime)
      ──► jit(model.apply + decode), per eval batch (grain)
      ──► host: score filter, rotated NMS, undo letterbox (original px)
      ──► metrics.evaluate_results, per split, τ from val

Splits: ``config.eval.split`` (default "test") carries Tables 3/4, mAP, PR
curves, overlays and simulated trials; ``config.eval.threshold_split`` ("val")
fixes the operating score threshold τ (max F1), and every split of
``config.eval.table2_splits`` that exists gives a row of Table 2. The data
come from ``config.data`` (``format``/``root``: the synthetic native dataset or
any public-format folder a loader reads); the network (and its input channel
set) from the checkpoint's own config.
"""

from __future__ import annotations

import heapq
import os
from collections.abc import Callable

import jax
import ml_collections
import numpy as np
from absl import logging
from tqdm import tqdm

from data_pipeline import augment, pipeline, vocabulary
from data_pipeline import config as data_config
from data_pipeline.formats import sources as sources_lib
from data_pipeline.sample import SampleError
from jgrasp.eval import decode as decode_lib
from jgrasp.eval import metrics, nms, report, sim_success, slices
from jgrasp.model import detector
from jgrasp.runtime import checkpoint, compile_cache, config_check

SourceFn = Callable[[str], object]


# --------------------------------------------------------------------------- checkpoints


def default_checkpoint(config: ml_collections.ConfigDict) -> str:
    """``<workdir>/ckpt/<step>`` of the best checkpoint by ``train.best_metric`` (chosen on the
    validation split), else the latest; a clear error when the experiment has not been trained."""
    ckpt_dir = os.path.join(config.workdir, "ckpt")
    missing = FileNotFoundError(
        f"no checkpoint under {ckpt_dir}: run make train EXP={config.name} first"
    )
    if not os.path.isdir(ckpt_dir) or not os.listdir(ckpt_dir):
        raise missing
    steps = checkpoint.checkpoint_steps(config.workdir)
    step = steps["best"] if steps["best"] is not None else steps["latest"]
    if step is None:
        raise missing
    return os.path.join(ckpt_dir, str(step))


def _run_name(path: str) -> str:
    parts = [p for p in os.path.normpath(path).split(os.sep) if p not in ("", ".")]
    # runs/<name>[/ckpt[/<step>]] -> "<name>" or "<name>@<step>"
    if "ckpt" in parts:
        i = parts.index("ckpt")
        name = parts[i - 1] if i else "ckpt"
        return f"{name}@{parts[i + 1]}" if i + 1 < len(parts) else name
    return parts[-1] if parts else path


def eval_data_config(
    config: ml_collections.ConfigDict, trained: ml_collections.ConfigDict | None, ckpt: str
) -> ml_collections.ConfigDict:
    """``config`` with the checkpoint's input contract and a class count that agrees.

    The contract is size, channels and normalisation: a network reads only what it was trained
    on. See :func:`jgrasp.runtime.checkpoint.trained_input_config`.
    """
    return checkpoint.trained_input_config(config, trained, ckpt)


# --------------------------------------------------------------------------- predictions


def make_predict_fn(model, eval_cfg, image_size: int, num_classes: int):
    """``(params, images [B, S, S, C]) -> decoded top-k candidates`` (input pixels), jitted.

    With ``eval_cfg.flip_tta`` the network also sees each image mirrored left-right, and its
    top-k candidates there, mapped back (:func:`jgrasp.eval.decode.unmirror`), join the first
    top-k: ``2 · top_k`` candidates per image for NMS, grouping and box voting.
    """

    flip = bool(eval_cfg.get("flip_tta", False))

    def predict(params, images):
        raw = detector.inference_raw(model, params, images)
        mirrored = detector.inference_raw(model, params, images[:, :, ::-1]) if flip else None
        return decode_lib.decode_views(
            raw,
            mirrored,
            image_size=image_size,
            num_classes=num_classes,
            top_k=int(eval_cfg.top_k),
            per_class=bool(eval_cfg.per_class_scores),
        )

    return jax.jit(predict)


def postprocess(
    grasps: np.ndarray,
    cls: np.ndarray,
    score: np.ndarray,
    eval_cfg,
    object_centre: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """One image's ``[K]`` candidates (input px) -> score filter -> rotated NMS -> one grasp per
    object -> box voting.

    Keeps at most ``eval_cfg.max_detections``. With ``eval_cfg.group_radius > 0`` a detection
    whose predicted object centre (``object_centre [K, 2]`` px, needed then) lies near a better
    one's is dropped (:func:`jgrasp.eval.nms.group_objects`). With ``eval_cfg.vote_iou > 0`` each
    kept rectangle is the score-weighted mean of the candidates it overlaps by that IoU
    (:func:`jgrasp.eval.nms.vote_boxes`). Configs and exported models without these fields do
    neither.
    """
    keep = np.flatnonzero(score >= eval_cfg.score_threshold)
    grasps, cls, score = grasps[keep].astype(np.float64), cls[keep], score[keep].astype(np.float64)
    classes = None if eval_cfg.nms_class_agnostic else cls
    group_radius = float(eval_cfg.get("group_radius", 0.0))
    kept = nms.rotated_nms(
        grasps,
        score,
        eval_cfg.nms_iou,
        classes=classes,
        # Grouping drops some of NMS's survivors, so NMS must not stop at the cap yet.
        max_detections=None if group_radius > 0 else int(eval_cfg.max_detections),
    )
    if group_radius > 0:
        if object_centre is None:
            raise ValueError("eval.group_radius > 0 needs the candidates' object centres")
        centres = np.asarray(object_centre, np.float64)[keep]
        kept = nms.group_objects(kept, grasps, centres, group_radius, classes)
        kept = kept[: int(eval_cfg.max_detections)]
    vote_iou = float(eval_cfg.get("vote_iou", 0.0))
    out = nms.vote_boxes(kept, grasps, score, vote_iou, classes) if vote_iou > 0 else grasps[kept]
    return {"grasps": out, "cls": cls[kept].astype(np.int64), "score": score[kept]}


def original_image_area(letterbox: np.ndarray, image_size: int) -> float:
    """Area (px²) of the image before letterboxing: the input minus the (centred) pads, rescaled."""
    scale, pad_x, pad_y = (float(v) for v in letterbox)
    return (image_size - 2 * pad_x) * (image_size - 2 * pad_y) / scale**2


def _scenario_name(scenario: int) -> str:
    """The name of scenario id ``scenario`` for an overlay title; "" if the vocabulary has none."""
    return vocabulary.SCENARIOS[scenario] if 0 <= scenario < len(vocabulary.SCENARIOS) else ""


def collect_results(
    config: ml_collections.ConfigDict,
    split: str,
    predict,
    params,
    source,
    *,
    max_images: int = 0,
    num_overlays: int = 0,
) -> tuple[list[dict], list[dict], list[dict]]:
    """Runs the network over ``split`` -> ``(results, overlays, skipped)``.

    Results, in original pixels, follow :mod:`jgrasp.eval.metrics`' layout plus ``index``.
    Overlays, in input pixels, are the ``num_overlays`` images with the lowest mean ground-truth
    visibility (ties: lower index). Skipped: ``{"index", "reason"}`` of each sample
    ``config.data.bad_sample="skip"`` left out.
    """
    eval_cfg, size = config.eval, int(config.data.image_size)
    total = len(source) if max_images <= 0 else min(max_images, len(source))
    iterator = pipeline.make_iterator(config, split, train=False, source=source)
    # hardest: a min-heap of ((−mean visibility, −index), arrival, overlay), the num_overlays
    # hardest so far.
    results, hardest, skipped = [], [], []
    truncated = 0
    with tqdm(total=total, desc=f"eval {split}", unit="img") as bar:
        for batch in iterator:
            out = jax.device_get(predict(params, batch["image"]))
            for b in np.flatnonzero(
                ~np.asarray(batch["valid"]) & (np.asarray(batch["index"]) >= 0)
            ):
                skipped.append(
                    {
                        "index": int(batch["index"][b]),
                        "reason": _skip_reason(source, int(batch["index"][b])),
                    }
                )
            for b in np.flatnonzero(batch["valid"]):
                if len(results) >= total:
                    break
                det = postprocess(
                    out["grasps"][b],
                    out["cls"][b],
                    out["score"][b],
                    eval_cfg,
                    out["object_centre"][b],
                )
                valid = batch["gt_valid"][b]
                truncated += int(valid.sum() == valid.shape[0])
                letterbox = batch["letterbox"][b]
                gt_input = batch["gt_grasps"][b][valid].astype(np.float64)
                visibility = batch["gt_visibility"][b][valid].astype(np.float64)
                results.append(
                    {
                        "index": int(batch["index"][b]),
                        "pred_grasps": augment.unletterbox_grasps(det["grasps"], letterbox).astype(
                            np.float64
                        ),
                        "pred_class": det["cls"],
                        "pred_score": det["score"],
                        "gt_grasps": augment.unletterbox_grasps(gt_input, letterbox).astype(
                            np.float64
                        ),
                        "gt_class": batch["gt_class"][b][valid].astype(np.int64),
                        "gt_object": batch["gt_object"][b][valid].astype(np.int64),
                        "gt_visibility": visibility,
                        "scenario": int(batch["scenario"][b]),
                        "image_area": original_image_area(letterbox, size),
                    }
                )
                if num_overlays and len(gt_input):
                    key = (-float(visibility.mean()), -int(batch["index"][b]))
                    scen = int(batch["scenario"][b])
                    item = {
                        "image": np.clip(batch["image"][b, ..., :3] * 255, 0, 255).astype(np.uint8),
                        "gt": gt_input,
                        "pred": det["grasps"],
                        "score": det["score"],
                        "title": f"#{int(batch['index'][b])} {_scenario_name(scen)}"
                        f" vis {visibility.mean():.2f}",
                    }
                    if len(hardest) < num_overlays:
                        heapq.heappush(hardest, (key, len(results), item))
                    elif key > hardest[0][0]:
                        heapq.heapreplace(hardest, (key, len(results), item))
                bar.update(1)
            if len(results) >= total:
                break
    if hasattr(iterator, "close"):
        iterator.close()
    if truncated:
        logging.warning(
            "%s: %d %s images have config.data.max_grasps=%d ground-truth grasps, "
            "probably truncated by the pipeline (raise max_grasps for exact recall)",
            config.data.root,
            truncated,
            split,
            config.data.max_grasps,
        )
    overlays = [item for _, _, item in sorted(hardest, key=lambda t: t[0], reverse=True)]
    return results, overlays, skipped


def _skip_reason(source, index: int) -> str:
    """Why sample ``index`` was skipped: the reader's error, read again (the pipeline logged it)."""
    try:
        source[index]
    except Exception as e:  # noqa: BLE001 - the message is the point
        return str(e).splitlines()[0][:300] if str(e) else type(e).__name__
    return "rejected by the input pipeline (see the log)"


# --------------------------------------------------------------------------- one checkpoint


def _default_source_fn(config: ml_collections.ConfigDict) -> SourceFn:
    def make(split: str):
        return sources_lib.make_source(config.data, split)

    return make


def evaluate_params(
    config: ml_collections.ConfigDict,
    predict,
    params,
    *,
    name: str,
    ckpt: str,
    source_fn: SourceFn | None = None,
    execute=None,
) -> dict:
    """Evaluates ``params`` on the configured splits -> a run dict for :func:`report.write_report`.

    Args:
      config: the experiment config (``data`` and ``eval`` are read).
      predict: ``(params, images) -> decoded candidates`` (:func:`make_predict_fn`).
      params: the network parameters.
      name, ckpt: the run's column title and checkpoint path (for the report).
      source_fn: ``split -> Source``; default ``formats.sources.make_source(config.data, split)``.
      execute: the simulated gripper trial (default ``data_pipeline.synth.gripper.execute_grasp``).
    """
    eval_cfg = config.eval
    num_classes = int(config.data.num_classes)
    source_fn = source_fn or _default_source_fn(config)

    wanted = [
        s
        for s in dict.fromkeys([*eval_cfg.table2_splits, eval_cfg.threshold_split, eval_cfg.split])
    ]
    results, overlays, sources, skipped = {}, [], {}, {}
    for split in wanted:
        try:
            source = source_fn(split)
            if len(source) == 0:
                raise SampleError(f"{config.data.root}: split {split!r} is empty")
        except (FileNotFoundError, SampleError) as e:
            if split == eval_cfg.split:
                raise
            logging.warning("skipping split %r: %s", split, e)
            continue
        cap = (
            eval_cfg.train_max_images
            if split == "train" and eval_cfg.train_max_images
            else eval_cfg.max_images
        )
        is_eval = split == eval_cfg.split
        results[split], ov, skipped[split] = collect_results(
            config,
            split,
            predict,
            params,
            source,
            max_images=int(cap),
            num_overlays=int(eval_cfg.num_overlays) if is_eval else 0,
        )
        sources[split] = source
        if is_eval:
            overlays = ov
            slices.annotate(
                results[split], source, eval_cfg
            )  # Table 3 slices, Table 4 object areas

    threshold_split = (
        eval_cfg.threshold_split if eval_cfg.threshold_split in results else eval_cfg.split
    )
    if threshold_split != eval_cfg.threshold_split:
        logging.warning(
            "no %r split: choosing the score threshold on %r itself",
            eval_cfg.threshold_split,
            eval_cfg.split,
        )
    tau = metrics.f1_optimal_threshold(
        results[threshold_split], eval_cfg.map_iou, match=eval_cfg.match
    )
    splits = {}
    for split in [s for s in wanted if s in results]:
        splits[split] = metrics.evaluate_results(
            results[split],
            num_classes=num_classes,
            scenarios=vocabulary.SCENARIOS,
            eval_cfg=eval_cfg,
            score_threshold=tau,
        )

    sim = None
    if eval_cfg.sim_num_scenes > 0:
        try:
            sim = sim_success.simulate(
                results[eval_cfg.split],
                sources[eval_cfg.split],
                num_scenes=int(eval_cfg.sim_num_scenes),
                top_k=int(eval_cfg.sim_top_k),
                scenarios=vocabulary.SCENARIOS,
                execute=execute,
            )
        except ImportError as e:
            logging.warning("simulated grasp trials skipped (%s)", e)
    # Table 2 rows in the configured order, the eval split last if it is not a Table 2 row.
    ordered = {s: splits[s] for s in [*eval_cfg.table2_splits, eval_cfg.split] if s in splits}
    return {
        "name": name,
        "ckpt": ckpt,
        "eval_split": eval_cfg.split,
        "score_threshold": tau,
        "threshold_split": threshold_split,
        "splits": ordered,
        "sim": sim,
        "overlays": overlays,
        "skipped": {s: v for s, v in skipped.items() if v},
    }


def _cached_predict_fn(cache: dict, model, run_config: ml_collections.ConfigDict):
    """:func:`make_predict_fn` of ``model`` under ``run_config``, made once per network and decoder.

    ``jax.jit`` caches compiled programs per function object (then per argument shapes), and
    :func:`make_predict_fn` makes a new one per call: so the function itself is kept, keyed by
    what it closes over (the model, the input size, the class count, the decoder settings).
    """
    size, num_classes = int(run_config.data.image_size), int(run_config.data.num_classes)
    key = (
        repr(model),
        size,
        num_classes,
        int(run_config.eval.top_k),
        bool(run_config.eval.per_class_scores),
        bool(run_config.eval.get("flip_tta", False)),
    )
    if key not in cache:
        cache[key] = make_predict_fn(model, run_config.eval, size, num_classes)
    return cache[key]


# --------------------------------------------------------------------------- entry point


def evaluate_for_config(
    config: ml_collections.ConfigDict,
    ckpt: str | None = None,
    compare=(),
    out: str | None = None,
    predict_fns: dict | None = None,
) -> dict[str, str]:
    """Evaluates ``ckpt`` and every ``compare`` checkpoint.

    ``ckpt`` defaults to :func:`default_checkpoint`, the best by validation. Writes
    ``report.md``, ``metrics.json`` and PNGs into ``out`` (default ``<workdir>/eval``), prints and
    returns their paths.

    ``predict_fns``: a dict the caller keeps across calls (e.g. one per sweep group) so that
    checkpoints of the same network reuse one jitted predict function and so one compile
    (:func:`_cached_predict_fn`); checkpoints within one call share them anyway.
    """
    # Everything that can fail is checked before the first checkpoint is evaluated.
    config_check.check_config(config)
    sources_lib.check_num_classes(config.data)
    paths = [ckpt or default_checkpoint(config), *(compare or [])]
    for path in paths:
        if not os.path.exists(path):
            raise FileNotFoundError(f"checkpoint {path} does not exist")
    if len(_default_source_fn(config)(config.eval.split)) == 0:
        raise SampleError(
            f"{config.data.root}: split {config.eval.split!r} (config.eval.split) is empty"
        )
    if "train" in config:  # eval-only configs may have no train section: no cache then
        compile_cache.enable(config.train.compilation_cache_dir)
    loaded = []
    for path in paths:
        params, trained = checkpoint.load_params(path)
        run_config = eval_data_config(config, trained, path)
        model_cfg = trained.model if trained is not None and "model" in trained else config.model
        num_classes = int(run_config.data.num_classes)
        model = detector.build_model(model_cfg, num_classes)
        detector.check_params(model, params, data_config.image_shape(run_config.data), path)
        loaded.append((path, run_config, model, params))
    runs = []
    predict_fns = {} if predict_fns is None else predict_fns
    for path, run_config, model, params in loaded:
        predict = _cached_predict_fn(predict_fns, model, run_config)
        runs.append(evaluate_params(run_config, predict, params, name=_run_name(path), ckpt=path))
    out = out or os.path.join(config.workdir, "eval")
    class_names = vocabulary.PART_CLASSES[: int(config.data.num_classes)]
    if len(class_names) < int(config.data.num_classes):
        class_names = tuple(f"class{i}" for i in range(int(config.data.num_classes)))
    written = report.write_report(runs, out, class_names)
    for kind, path in written.items():
        print(f"{kind:>12}: {path}")
    for r in runs:
        for split, items in r["skipped"].items():
            print(
                f"warning: {r['name']}: {len(items)} {split} images skipped "
                f"(config.data.bad_sample='skip') and not scored, "
                f"e.g. #{items[0]['index']}: {items[0]['reason']} (listed in the report)"
            )
    return written
