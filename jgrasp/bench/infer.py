"""Inference latency: ``python -m jgrasp.bench.infer [--variants n,s] [--sizes 320,640] ...``.

Per model variant and input size, the same randomly initialised network behind
both :class:`~jgrasp.export.predictor.Predictor` backends (JAX jit on CPU and
ONNX Runtime CPU, the latter exported with :mod:`jgrasp.export.onnx_export`), batch 1,
on one synthetic 640 × 480 RGB-D frame with channels "full". Per frame, three stages
timed separately, the backends interleaved frame by frame so that load drifts hit
both alike:

* pre-processing: letterbox + Eq. 1 channels (depth normalisation, edges, prior);
* inference: the network;
* post-processing: decode (top-k) + score filter + rotated NMS + letterbox undo.

ONNX Runtime runs as the Predictor runs it, idle pool threads sleeping; ``--ort-spin``
gives it its default busy-waiting threads instead (faster alone on an idle CPU; its spinning
threads also slow down whatever runs between two inferences, the other backend included).

Median and 95th percentile over ``--frames`` frames after ``--warmup`` frames. Writes
``runs/bench/infer.json`` and a Markdown table (``infer.md``) and prints the CPU model,
its SIMD flags, the thread counts and the load average.
Random parameters give a different number of NMS candidates than a trained network,
so post-processing is the least representative column.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import cv2
import jax
import ml_collections
import numpy as np
import onnxruntime
from tqdm import tqdm

from data_pipeline import config as data_config
from data_pipeline.synth.rectangles import synthetic_samples
from jgrasp.bench import results as results_lib
from jgrasp.eval import config as eval_config
from jgrasp.export import contract as contract_lib
from jgrasp.export import onnx_export, trained
from jgrasp.export.predictor import JaxBackend, OnnxBackend, Predictor
from jgrasp.model import config as model_config
from jgrasp.model import detector
from jgrasp.ops import cpu as cpu_info

STAGES = ("pre", "infer", "post", "total")
BACKENDS = {"jax": "JAX jit", "onnxruntime": "ONNX Runtime"}


def bench_config(variant: str, size: int) -> ml_collections.ConfigDict:
    """A run config with the defaults of every section but the network's variant and input size."""
    c = ml_collections.ConfigDict({"name": f"bench-{variant}{size}"})
    c.data = data_config.default()
    c.data.image_size = size
    c.data.channels = "full"
    c.model = model_config.model_default()
    c.model.variant = variant
    c.eval = eval_config.default()
    return c


def random_run(config, seed: int = 0) -> trained.TrainedRun:
    """A :class:`~jgrasp.export.trained.TrainedRun` of random parameters.

    Shapes from an abstract init (``jax.eval_shape``), values drawn in numpy: ``model.init`` is
    only traced, never compiled.
    """
    model = detector.build_model(config.model, int(config.data.num_classes))
    s = int(config.data.image_size)
    shapes = jax.eval_shape(
        model.init, jax.random.key(0), jax.ShapeDtypeStruct((1, s, s, 6), np.float32)
    )["params"]
    rng = np.random.default_rng(seed)

    def draw(path, leaf):
        name = str(path[-1].key)
        if name == "kernel":
            return rng.normal(0.0, np.sqrt(1.0 / np.prod(leaf.shape[:-1])), leaf.shape).astype(
                np.float32
            )
        return ((1.0 if name == "scale" else 0.0) + rng.normal(0.0, 0.05, leaf.shape)).astype(
            np.float32
        )

    params = jax.tree_util.tree_map_with_path(draw, shapes)
    yy, xx = np.mgrid[0:64, 0:64] / 63.0
    prior = np.exp(-((xx - 0.5) ** 2 + (yy - 0.5) ** 2) / 0.08).astype(np.float32)
    contract = contract_lib.from_run_config(config, prior_sha256=contract_lib.prior_digest(prior))
    return trained.TrainedRun(model, params, config, contract, prior, "", "(random)", 0)


def time_frame(predictor: Predictor, rgb: np.ndarray, depth: np.ndarray) -> dict[str, float]:
    """Seconds per stage for one frame."""
    t0 = time.perf_counter()
    image, letterbox = predictor.preprocess(rgb, depth)
    t1 = time.perf_counter()
    raw = predictor.infer(image[None])
    t2 = time.perf_counter()
    predictor.postprocess(raw, letterbox[None])
    t3 = time.perf_counter()
    return {"pre": t1 - t0, "infer": t2 - t1, "post": t3 - t2, "total": t3 - t0}


def summarise(times: list[dict[str, float]]) -> dict[str, dict[str, float]]:
    return {
        k: {
            "median_ms": float(np.median([t[k] for t in times]) * 1e3),
            "p95_ms": float(np.percentile([t[k] for t in times], 95) * 1e3),
        }
        for k in STAGES
    }


def bench_one(
    variant: str,
    size: int,
    frame: dict,
    *,
    frames: int,
    warmup: int,
    threads: int,
    workdir: str,
    spin: bool = False,
    flip_tta: bool = False,
) -> dict:
    """Both backends on one (variant, size): ``{"jax": stats, "onnxruntime": stats, ...}``.

    ``flip_tta``: the predictors also run each frame's mirror image (``eval.flip_tta``).
    """
    config = bench_config(variant, size)
    config.eval.flip_tta = flip_tta
    run = random_run(config)
    out = os.path.join(workdir, f"{variant}{size}")
    os.makedirs(out, exist_ok=True)
    t = time.perf_counter()
    path = os.path.join(out, onnx_export.MODEL_FILE)
    with open(path, "wb") as f:
        f.write(onnx_export.to_onnx(run).SerializeToString())
    np.save(os.path.join(out, contract_lib.PRIOR_FILE), run.prior)
    export_s = time.perf_counter() - t
    predictors = {
        "jax": Predictor(run.contract, JaxBackend(run.model, run.params), run.prior, "jax"),
        "onnxruntime": Predictor(
            run.contract, OnnxBackend(path, threads, spin=spin), run.prior, path
        ),
    }
    # Same answer from both before timing them.
    image, letterbox = predictors["jax"].preprocess(frame["rgb"], frame["depth"])
    raw = {k: p.infer(image[None]) for k, p in predictors.items()}
    times = {k: [] for k in predictors}
    for i in tqdm(range(warmup + frames), desc=f"{variant}@{size}", unit="frame", leave=False):
        for name, predictor in predictors.items():
            t_frame = time_frame(predictor, frame["rgb"], frame["depth"])
            if i >= warmup:
                times[name].append(t_frame)
    dets = len(predictors["onnxruntime"].postprocess(raw["onnxruntime"], letterbox[None])[0])
    return {
        "variant": variant,
        "size": size,
        "export_s": export_s,
        "max_abs_diff": float(np.abs(raw["jax"] - raw["onnxruntime"]).max()),
        "detections": dets,
        "parameters": detector.parameter_count(run.params),
        **{k: summarise(v) for k, v in times.items()},
    }


def markdown(rows: list[dict], header: str) -> str:
    lines = [
        header,
        "",
        "| variant | px | backend | pre ms | infer ms | post ms | total ms (p95) | pre+post % |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        for backend in BACKENDS:
            s = r[backend]
            pre_ms, infer_ms, post_ms, total_ms = (s[stage]["median_ms"] for stage in STAGES)
            share = 100 * (pre_ms + post_ms) / total_ms
            lines.append(
                f"| {r['variant']} | {r['size']} | {BACKENDS[backend]} | "
                f"{pre_ms:.2f} | {infer_ms:.2f} | {post_ms:.2f} | "
                f"{total_ms:.2f} ({s['total']['p95_ms']:.2f}) | {share:.0f} |"
            )
    lines.append("")
    lines.append(
        "ONNX Runtime / JAX speed-up (median inference, median total): "
        + "; ".join(
            f"{r['variant']}@{r['size']} {_speedup(r, 'infer'):.2f}x, {_speedup(r, 'total'):.2f}x"
            for r in rows
        )
    )
    return "\n".join(lines)


def _speedup(row: dict, stage: str) -> float:
    """JAX's median ``stage`` time over ONNX Runtime's in one result row (> 1: ORT is faster)."""
    return row["jax"][stage]["median_ms"] / row["onnxruntime"][stage]["median_ms"]


def targets(rows: list[dict]) -> list[str]:
    """The issue's targets, met or missed by how much."""
    out = []
    for r in rows:
        ort_, jax_ = r["onnxruntime"], r["jax"]
        if (r["variant"], r["size"]) == ("n", 320):
            v = ort_["infer"]["median_ms"]
            verdict = "met" if v <= 8 else f"missed by {v - 8:.2f} ms"
            out.append(f"ORT inference n@320 {v:.2f} ms (target <= 8 ms): {verdict}")
        share = (ort_["pre"]["median_ms"] + ort_["post"]["median_ms"]) / ort_["total"]["median_ms"]
        out.append(
            f"ORT {r['variant']}@{r['size']} pre+post {100 * share:.0f} % of total "
            f"(target <= 25 %): {'met' if share <= 0.25 else 'missed'}"
        )
        speedup = jax_["infer"]["median_ms"] / ort_["infer"]["median_ms"]
        out.append(
            f"ORT vs JAX inference {r['variant']}@{r['size']} {speedup:.2f}x (target >= 1.5x): "
            f"{'met' if speedup >= 1.5 else 'missed'}"
        )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--variants", default="n,s")
    parser.add_argument("--sizes", default="320,640")
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--warmup", type=int, default=10)
    parser.add_argument(
        "--threads", type=int, default=os.cpu_count(), help="ONNX Runtime intra-op threads"
    )
    parser.add_argument(
        "--ort-spin", action="store_true", help="ONNX Runtime pool threads busy-wait"
    )
    parser.add_argument(
        "--flip-tta",
        action="store_true",
        help="each frame's mirror image through the network too (eval.flip_tta)",
    )
    parser.add_argument("--out", default="runs/bench/infer.json")
    args = parser.parse_args()

    cpu = cpu_info.describe()
    threads = {
        "onnxruntime_intra_op": args.threads,
        "onnxruntime_spinning": args.ort_spin,
        "jax": f"XLA:CPU default ({os.cpu_count()} cores)",
        "opencv": cv2.getNumThreads(),
    }
    print(f"CPU: {cpu['model']}, {cpu['cores']} cores, flags: {' '.join(cpu['flags'])}")
    spinning = "on" if args.ort_spin else "off"
    print(
        f"threads: ONNX Runtime intra-op {args.threads} (spinning {spinning}), "
        f"JAX {threads['jax']}, OpenCV {threads['opencv']}"
    )
    res = results_lib.start(
        cpu=cpu,
        threads=threads,
        frames=args.frames,
        warmup=args.warmup,
        batch=1,
        flip_tta=args.flip_tta,
        versions={"jax": jax.__version__, "onnxruntime": onnxruntime.__version__},
        date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    )
    sample = synthetic_samples(1, 480, 640, seed=0)[0]
    frame = {"rgb": sample["rgb"], "depth": sample["depth"]}
    rows = []
    with tempfile.TemporaryDirectory(prefix="jgrasp-bench-infer-") as workdir:
        for variant in args.variants.split(","):
            for size in (int(s) for s in args.sizes.split(",")):
                row = bench_one(
                    variant,
                    size,
                    frame,
                    frames=args.frames,
                    warmup=args.warmup,
                    threads=args.threads,
                    workdir=workdir,
                    spin=args.ort_spin,
                    flip_tta=args.flip_tta,
                )
                rows.append(row)
                jax_ms = row["jax"]["total"]["median_ms"]
                ort_ms = row["onnxruntime"]["total"]["median_ms"]
                print(
                    f"{variant}@{size}: JAX total {jax_ms:.2f} ms, ORT total {ort_ms:.2f} ms "
                    f"(max |Δraw| {row['max_abs_diff']:.2g})",
                    flush=True,
                )
    res["rows"] = rows
    header = (
        f"Inference latency, batch 1, 640x480 RGB-D frame, channels full; {cpu['model']} "
        f"({cpu['cores']} cores; {' '.join(cpu['flags'])}); "
        f"ONNX Runtime {onnxruntime.__version__} with {args.threads} intra-op threads "
        f"(spinning {spinning}), JAX {jax.__version__}; "
        f"test-time mirroring {'on' if args.flip_tta else 'off'}; "
        f"median (p95) over {args.frames} frames after {args.warmup}; {res['date']}."
    )
    table = markdown(rows, header)
    res["targets"] = targets(rows)
    print(table)
    print("\n".join(res["targets"]))
    results_lib.finish(res, args.out)
    md = os.path.splitext(args.out)[0] + ".md"
    with open(md, "w") as f:
        f.write(table + "\n\n" + "\n".join(f"- {t}" for t in res["targets"]) + "\n")
    print(f"wrote {md}")


if __name__ == "__main__":
    main()
