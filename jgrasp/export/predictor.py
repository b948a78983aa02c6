"""One predictor, two backends: RGB(-D) observations -> rotated grasp detections in original pixels.

::

    rgb [H, W, 3] uint8, depth [H, W] m ──► pipeline.preprocess (letterbox + Eq. 1, the function
        training and eval use) ──► backend: ONNX Runtime session | jitted JAX model.apply
        ──► raw head [B, P, C + 9] ──► eval.decode (top-k) ──► eval.run.postprocess (score filter,
        rotated NMS) ──► augment.unletterbox_grasps ──► Detections

Everything the predictor needs to know about the network comes from its
:class:`~jgrasp.export.contract.Contract` (the ONNX metadata, or the checkpoint's
config through the same constructor), never from the experiment config. A
Predictor holds its session / compiled function and nothing global, so several
can live side by side.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from collections.abc import Sequence

import jax
import numpy as np
import onnx
import onnxruntime as ort

from data_pipeline import augment, pipeline
from data_pipeline.formats import common
from data_pipeline.sample import SampleError
from jgrasp.eval import decode as decode_lib
from jgrasp.eval import run as eval_run
from jgrasp.export import contract as contract_lib
from jgrasp.export import trained as trained_lib
from jgrasp.model import detector


@dataclasses.dataclass(frozen=True)
class Detections:
    """One image's grasps after NMS, best first.

    ``grasps [N, 5]`` float64 (cx, cy, w, h, θ) in original-image pixels / radians (θ = closing
    direction, :mod:`jgrasp.core.geometry`); ``cls [N]`` int64; ``score [N]`` float64 in [0, 1].
    """

    grasps: np.ndarray
    cls: np.ndarray
    score: np.ndarray
    class_names: tuple[str, ...]

    def __len__(self) -> int:
        return len(self.score)

    def to_json(self) -> list[dict]:
        """``[{cx, cy, w, h, theta, cls, class_name, score}]`` (plain floats/ints)."""
        return [
            {
                "cx": float(g[0]),
                "cy": float(g[1]),
                "w": float(g[2]),
                "h": float(g[3]),
                "theta": float(g[4]),
                "cls": int(c),
                "class_name": self.class_names[int(c)],
                "score": float(s),
            }
            for g, c, s in zip(self.grasps, self.cls, self.score, strict=True)
        ]


class OnnxBackend:
    """``images [B, S, S, C] float32 -> raw [B, P, C + 9] float32`` in an ONNX Runtime CPU session.

    ``threads``: intra-op threads (0 = ONNX Runtime's default, the physical cores). ``spin``: let
    idle pool threads busy-wait for the next op (ONNX Runtime's default). Off here: host pre- and
    post-processing run between two inferences and other processes share the cores, and spinning
    threads take the cores they need; alone on an idle CPU spinning is faster
    (``make bench-infer ARGS=--ort-spin``).
    """

    name = "onnxruntime"

    def __init__(self, path: str, threads: int = 0, spin: bool = False):
        options = ort.SessionOptions()
        options.intra_op_num_threads = int(threads)  # 0 = ONNX Runtime's default (physical cores)
        options.log_severity_level = 3  # errors only: its warnings are not for the user's console
        options.add_session_config_entry("session.intra_op.allow_spinning", "1" if spin else "0")
        self.session = ort.InferenceSession(path, options, providers=["CPUExecutionProvider"])
        self.input_name = self.session.get_inputs()[0].name

    def __call__(self, images: np.ndarray) -> np.ndarray:
        return self.session.run(None, {self.input_name: np.ascontiguousarray(images, np.float32)})[
            0
        ]


@functools.partial(jax.jit, static_argnums=0)
def _forward(model, params, images):
    # The model is static (a hashable linen module), so predictors of one model share the compile.
    return detector.inference_raw(model, params, images)


class JaxBackend:
    """The same function through ``jax.jit(model.apply)`` on the default JAX device."""

    name = "jax"

    def __init__(self, model, params):
        self._model = model
        self._params = jax.device_put(params)

    def __call__(self, images: np.ndarray) -> np.ndarray:
        return np.asarray(_forward(self._model, self._params, np.asarray(images, np.float32)))


class Predictor:
    """Observations -> :class:`Detections` with one backend (see the module docstring).

    Build with :meth:`from_onnx` or :meth:`from_checkpoint`; ``predict`` for one image,
    ``predict_batch`` for several (one forward pass); ``preprocess`` / ``infer`` /
    ``postprocess`` are the three stages, separately callable (the latency benchmark times them).
    """

    def __init__(
        self, contract: contract_lib.Contract, backend, prior: np.ndarray | None, name: str = ""
    ):
        if contract.channels == "full" and prior is None:
            raise contract_lib.ContractError(
                f"{name or 'model'}: a channels='full' model needs its grasp prior"
            )
        self.contract, self.backend, self.prior, self.name = contract, backend, prior, name
        self._data_cfg = contract.data_config()
        self._eval_cfg = contract.eval_config()

    # --------------------------------------------------------------------------- constructors

    @classmethod
    def from_onnx(cls, path: str, *, threads: int = 0, image_size: int | None = None) -> Predictor:
        """An ONNX Runtime predictor for an exported ``model.onnx``, its contract and prior file.

        ``image_size``: when given, the file must have been exported for this input side.
        """
        if not os.path.isfile(path):
            raise FileNotFoundError(
                f"{path}: no such ONNX file (make export EXP=<name> writes one)"
            )
        try:
            model = onnx.load(path, load_external_data=False)
        except Exception as e:  # noqa: BLE001 - any parse failure means the same to the user
            raise contract_lib.ContractError(
                f"{path}: not a readable ONNX model ({type(e).__name__}: {e})"
            ) from e
        contract = contract_lib.from_metadata({p.key: p.value for p in model.metadata_props}, path)
        _check_graph_input(model, contract, path)
        if image_size is not None and int(image_size) != contract.image_size:
            raise contract_lib.ContractError(
                f"{path}: exported for {contract.image_size} px inputs, but "
                f"{image_size} px are asked for (config.data.image_size)"
            )
        prior = contract_lib.read_prior(contract, path)
        return cls(contract, OnnxBackend(path, threads), prior, name=path)

    @classmethod
    def from_checkpoint(cls, path: str, *, image_size: int | None = None) -> Predictor:
        """A JAX predictor for a run directory (best checkpoint), its ``ckpt/`` or a step folder."""
        run = trained_lib.load_trained(path)
        if image_size is not None and int(image_size) != run.contract.image_size:
            raise contract_lib.ContractError(
                f"{run.step_dir}: trained on {run.contract.image_size} px inputs, "
                f"but {image_size} px are asked for (config.data.image_size)"
            )
        return cls.from_trained(run)

    @classmethod
    def from_trained(cls, run) -> Predictor:
        """A JAX predictor for a loaded :class:`~jgrasp.export.trained.TrainedRun`."""
        return cls(run.contract, JaxBackend(run.model, run.params), run.prior, name=run.step_dir)

    # --------------------------------------------------------------------------- stages

    def preprocess(
        self, rgb: np.ndarray, depth: np.ndarray | None, name: str = ""
    ) -> tuple[np.ndarray, np.ndarray]:
        """One observation -> ``(image [S, S, C] float32, letterbox [3])``.

        The preprocessing of eval batches: :func:`pipeline.preprocess`.

        ``rgb [H, W, 3] uint8``; ``depth [H, W]`` metres (0 or NaN = hole), or ``None`` for a
        model trained on RGB only. ``name`` (a file) goes into error messages.
        """
        name = name or "image"
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3:
            channels = 1 if rgb.ndim == 2 else (rgb.shape[2] if rgb.ndim == 3 else "?")
            raise SampleError(
                f"{name}: expected an RGB image [H, W, 3], got {channels} channel(s) {rgb.shape}"
            )
        if rgb.dtype != np.uint8:
            raise SampleError(f"{name}: expected an 8-bit RGB image, got {rgb.dtype}")
        if depth is None:
            if self.contract.needs_depth:
                raise SampleError(
                    f"{name}: no depth, but {self.name or 'the model'} was trained on channels="
                    f"{self.contract.channels!r} ({', '.join(self.contract.channel_order)}) and "
                    "needs a depth image beside it"
                )
            depth = np.zeros(rgb.shape[:2], np.float32)  # unused by the "rgb" channel set
        else:
            depth = np.asarray(depth)
            if depth.ndim == 3 and depth.shape[2] == 1:
                depth = depth[..., 0]
            if depth.shape != rgb.shape[:2]:
                raise SampleError(
                    f"{name}: depth is {depth.shape}, the image {rgb.shape[:2]}: they must match"
                )
            depth = common.clean_depth(depth.astype(np.float32), "zero", name)
        return pipeline.preprocess(rgb, depth, self._data_cfg, self.prior)

    def infer(self, images: np.ndarray) -> np.ndarray:
        """``images [B, S, S, C] float32 -> raw head [B, P, C + 9] float32`` on the backend.

        With the contract's ``flip_tta`` the images and their left-right mirror images go through
        the backend as one batch, and each image's two raw heads come side by side: ``[B, P,
        2 (C + 9)]``, the mirror image's second (:meth:`postprocess` reads them so).
        """
        if not self._eval_cfg.flip_tta:
            return self.backend(images)
        both = self.backend(np.concatenate([images, images[:, :, ::-1]]))
        return np.concatenate([both[: len(images)], both[len(images) :]], axis=-1)

    def postprocess(self, raw: np.ndarray, letterboxes: np.ndarray) -> list[Detections]:
        """``raw`` (:meth:`infer`'s), ``letterboxes [B, 3]`` -> one :class:`Detections` per image.

        With ``flip_tta`` the mirror image's candidates, mapped back
        (:func:`jgrasp.eval.decode.unmirror`), join the image's before NMS, as in evaluation
        (:func:`jgrasp.eval.run.make_predict_fn`).
        """
        c, e = self.contract, self._eval_cfg
        views = np.split(np.asarray(raw), 2, axis=-1) if e.flip_tta else (raw, None)
        out = jax.device_get(
            decode_lib.decode_views(
                *views,
                image_size=c.image_size,
                num_classes=c.num_classes,
                top_k=int(e.top_k),
                per_class=bool(e.per_class_scores),
            )
        )
        dets = []
        for b in range(len(raw)):
            d = eval_run.postprocess(
                out["grasps"][b], out["cls"][b], out["score"][b], e, out["object_centre"][b]
            )
            grasps = augment.unletterbox_grasps(d["grasps"], letterboxes[b]).astype(np.float64)
            dets.append(Detections(grasps.reshape(-1, 5), d["cls"], d["score"], c.class_names))
        return dets

    # --------------------------------------------------------------------------- end to end

    def predict(
        self, rgb: np.ndarray, depth: np.ndarray | None = None, name: str = ""
    ) -> Detections:
        """One image -> its detections (see :meth:`preprocess` for the inputs)."""
        return self.predict_batch([rgb], None if depth is None else [depth], names=[name])[0]

    def predict_batch(
        self,
        rgbs: Sequence[np.ndarray],
        depths: Sequence[np.ndarray | None] | None = None,
        names: Sequence[str] | None = None,
    ) -> list[Detections]:
        """Several images (any sizes) -> detections per image, one ``[B, S, S, C]`` forward pass."""
        depths = [None] * len(rgbs) if depths is None else list(depths)
        names = [""] * len(rgbs) if names is None else list(names)
        if not (len(rgbs) == len(depths) == len(names)) or not len(rgbs):
            raise ValueError(
                f"{len(rgbs)} images, {len(depths)} depths, {len(names)} names: "
                "need as many of each, > 0"
            )
        inputs = [self.preprocess(r, d, n) for r, d, n in zip(rgbs, depths, names, strict=True)]
        images = np.stack([i for i, _ in inputs])
        letterboxes = np.stack([letterbox for _, letterbox in inputs])
        return self.postprocess(self.infer(images), letterboxes)


def _check_graph_input(model, contract: contract_lib.Contract, path: str) -> None:
    """The ONNX graph must take ``[B, S, S, C]`` with the contract's ``S`` and ``C``."""
    inputs = [
        i for i in model.graph.input if i.name not in {t.name for t in model.graph.initializer}
    ]
    if len(inputs) != 1:
        raise contract_lib.ContractError(
            f"{path}: expected one graph input, got {[i.name for i in inputs]}"
        )
    dims = [
        d.dim_value if d.HasField("dim_value") else d.dim_param
        for d in inputs[0].type.tensor_type.shape.dim
    ]
    want = [contract.image_size, contract.image_size, contract.num_channels]
    if len(dims) != 4 or dims[1:] != want:
        raise contract_lib.ContractError(
            f"{path}: graph input {inputs[0].name} is {dims}, "
            f"but its metadata says [B, {want[0]}, {want[1]}, {want[2]}] "
            f"({contract.channels}: {', '.join(contract.channel_order)})"
        )
