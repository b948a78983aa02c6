"""The input/output contract of an exported model: what a predictor needs to feed it and read it.

One :class:`Contract` describes a trained network to whoever runs it, with no
second copy of the experiment config: the input side ``S`` and channel set
(Eq. 1, in tensor order), the normalisation constants of
:func:`data_pipeline.features.input_channels`, the class names, the head's
strides and angle encoding, the decoding / NMS settings, and where it came from
(jgrasp version, git commit, checkpoint step). It is built from a run's config
(:func:`from_run_config`) and travels in the ONNX file's ``metadata_props``
under ``jgrasp.*`` keys (:func:`to_metadata` / :func:`from_metadata`).

The grasp-prior table ``M_g`` the network trained with (``channels="full"``)
is part of the contract too: a side file beside the ONNX file, named in the
metadata together with its SHA-256 (:func:`read_prior`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from importlib import metadata

import ml_collections
import numpy as np

from data_pipeline import config as data_config
from data_pipeline import features, vocabulary
from data_pipeline.formats import native
from jgrasp.core import grid
from jgrasp.core.errors import UserError

# 2: the raw head gained the object-centre channels C+7:C+9 (models of version 1 have C + 7).
CONTRACT_VERSION = 2
ANGLE_ENCODING = "sin2theta_cos2theta"
"""Head channels ``C+5:C+7`` are ``(sin 2θ, cos 2θ)``, unnormalised; θ = atan2 / 2.

See :mod:`jgrasp.core.grid`.
"""
INPUT_NAME, OUTPUT_NAME = "images", "raw"
PREFIX = "jgrasp."
PRIOR_FILE = native.GRASP_PRIOR_FILE


class ContractError(UserError):
    """An exported model whose contract is missing, incomplete or does not fit what is asked."""


@dataclasses.dataclass(frozen=True)
class Contract:
    """What a predictor needs to know about a trained network (see the module docstring).

    Attributes:
      image_size: input side ``S`` px; the network takes ``[B, S, S, C] float32``.
      channels: ``config.data.channels`` ("rgb" | "rgbd" | "full").
      channel_order: names of the ``C`` input channels in tensor order.
      depth_scale, depth_clip: depth channel = clip((depth_m − median valid depth) / depth_scale,
        ±depth_clip), holes 0 (metres per unit, units).
      pad_value: letterbox padding value, every channel.
      class_names: one name per class ``C``.
      strides: head levels' strides in px.
      decode: ``top_k``, ``per_class_scores``, ``score_threshold``, ``nms_iou``,
        ``nms_class_agnostic``, ``max_detections``, ``vote_iou``, ``group_radius``, ``flip_tta``
        (``config.eval``'s fields; the last three are 0 / False for models exported before they
        existed).
      source: provenance: ``experiment``, ``checkpoint``, ``checkpoint_step``, ``jgrasp_version``,
        ``git_commit``, ``train_git_commit`` (strings; empty when unknown).
      prior_file, prior_sha256: the grasp-prior side file (a name beside the model) and its
        digest; empty unless ``channels == "full"``.
    """

    image_size: int
    channels: str
    channel_order: tuple[str, ...]
    depth_scale: float
    depth_clip: float
    pad_value: float
    class_names: tuple[str, ...]
    strides: tuple[int, ...]
    decode: dict
    source: dict
    prior_file: str = ""
    prior_sha256: str = ""

    @property
    def num_classes(self) -> int:
        return len(self.class_names)

    @property
    def num_channels(self) -> int:
        return len(self.channel_order)

    @property
    def needs_depth(self) -> bool:
        """True when an input channel is computed from depth (D, M_e, M_g)."""
        return self.channels != "rgb"

    def data_config(self) -> ml_collections.ConfigDict:
        """The ``config.data`` fields that :func:`data_pipeline.pipeline.preprocess` reads."""
        return ml_collections.ConfigDict(
            {
                "image_size": self.image_size,
                "channels": self.channels,
                "depth_scale": self.depth_scale,
                "depth_clip": self.depth_clip,
                "pad_value": self.pad_value,
            }
        )

    def eval_config(self) -> ml_collections.ConfigDict:
        """The decoding and NMS fields of ``config.eval`` (:func:`jgrasp.eval.run.postprocess`)."""
        return ml_collections.ConfigDict({**_OPTIONAL_DECODE_FIELDS, **dict(self.decode)})


_DECODE_FIELDS = (
    "top_k",
    "per_class_scores",
    "score_threshold",
    "nms_iou",
    "nms_class_agnostic",
    "max_detections",
)
# Decode fields added later, with the value that reproduces a model exported without them.
_OPTIONAL_DECODE_FIELDS = {"vote_iou": 0.0, "group_radius": 0.0, "flip_tta": False}


def class_names_for(num_classes: int) -> tuple[str, ...]:
    """The vocabulary's part names when they cover ``num_classes``, else ``class0, class1, ...``."""
    names = vocabulary.PART_CLASSES[:num_classes]
    return (
        tuple(names)
        if len(names) == num_classes
        else tuple(f"class{i}" for i in range(num_classes))
    )


def jgrasp_version() -> str:
    try:
        return metadata.version("jgrasp")
    except metadata.PackageNotFoundError:
        return ""


def from_run_config(
    config: ml_collections.ConfigDict,
    *,
    checkpoint: str = "",
    step: int | None = None,
    git_commit: str = "",
    train_git_commit: str = "",
    prior_sha256: str = "",
) -> Contract:
    """The contract of a network trained with ``config`` (a run's resolved config)."""
    data = config.data
    channels = str(data.channels)
    data_config.num_input_channels(channels)  # raises on an unknown set
    eval_cfg = config.eval
    return Contract(
        image_size=int(data.image_size),
        channels=channels,
        channel_order=tuple(data_config.CHANNEL_SETS[channels]),
        depth_scale=float(data.depth_scale),
        depth_clip=float(data.depth_clip),
        pad_value=float(data.pad_value),
        class_names=class_names_for(int(data.num_classes)),
        strides=tuple(grid.STRIDES),
        decode={
            **{k: eval_cfg[k] for k in _DECODE_FIELDS},
            **{k: eval_cfg.get(k, v) for k, v in _OPTIONAL_DECODE_FIELDS.items()},
        },
        source={
            "experiment": str(config.get("name", "")),
            "checkpoint": checkpoint,
            "checkpoint_step": "" if step is None else str(int(step)),
            "jgrasp_version": jgrasp_version(),
            "git_commit": git_commit or "",
            "train_git_commit": train_git_commit or "",
        },
        prior_file=PRIOR_FILE if channels == "full" else "",
        prior_sha256=prior_sha256 if channels == "full" else "",
    )


# --------------------------------------------------------------------------- ONNX metadata


def to_metadata(contract: Contract) -> dict[str, str]:
    """``metadata_props`` entries (all strings): one ``jgrasp.<field>`` per contract field."""
    c = contract
    out = {
        "contract_version": str(CONTRACT_VERSION),
        "input_name": INPUT_NAME,
        "output_name": OUTPUT_NAME,
        "input_layout": "NHWC [B, S, S, C] float32",
        "output_layout": "[B, P, C + 9] float32 raw head (jgrasp.core.grid): "
        "class logits | obj | tx ty | log w/s, log h/s | sin2θ cos2θ | object dx dy; "
        "P = Σ (S / stride)²",
        "image_size": str(c.image_size),
        "channels": c.channels,
        "channel_order": ",".join(c.channel_order),
        "normalisation": json.dumps(
            {
                "rgb": "uint8 / 255",
                "depth_scale_m": c.depth_scale,
                "depth_clip": c.depth_clip,
                "depth_reference": (
                    "median of the valid depth (> 0 m) inside the letterboxed image; holes -> 0"
                ),
                "edge": "data_pipeline.features.edge_map, [0, 1]",
                "prior": "data_pipeline.features.grasp_prior_map with the prior file, [0, 1]",
                "pad_value": c.pad_value,
                "letterbox": "centred, aspect kept (data_pipeline.augment.letterbox_affine)",
            }
        ),
        "class_names": json.dumps(list(c.class_names)),
        "strides": ",".join(str(s) for s in c.strides),
        "angle_encoding": ANGLE_ENCODING,
        "decode": json.dumps(c.decode, sort_keys=True),
        "prior_file": c.prior_file,
        "prior_sha256": c.prior_sha256,
        **{k: str(v) for k, v in c.source.items()},
    }
    return {PREFIX + k: v for k, v in out.items()}


_REQUIRED = (
    "contract_version",
    "image_size",
    "channels",
    "channel_order",
    "normalisation",
    "class_names",
    "strides",
    "angle_encoding",
    "decode",
)


def from_metadata(props: dict[str, str], path: str) -> Contract:
    """Parses ``metadata_props`` back into a Contract.

    Raises :class:`ContractError` naming ``path`` if the metadata is unusable.
    """
    got = {k[len(PREFIX) :]: v for k, v in props.items() if k.startswith(PREFIX)}
    missing = [k for k in _REQUIRED if k not in got]
    if missing:
        what = (
            "has no jgrasp contract metadata"
            if len(missing) == len(_REQUIRED)
            else f"lacks contract metadata {[PREFIX + k for k in missing]}"
        )
        raise ContractError(
            f"{path}: {what}; export it with `jgrasp export` (make export EXP=<name>)"
        )
    if got["contract_version"] != str(CONTRACT_VERSION):
        raise ContractError(
            f"{path}: contract version {got['contract_version']}, this jgrasp reads "
            f"{CONTRACT_VERSION}; re-export it with this version"
        )
    if got["angle_encoding"] != ANGLE_ENCODING:
        raise ContractError(
            f"{path}: angle encoding {got['angle_encoding']!r}, expected {ANGLE_ENCODING!r}"
        )
    try:
        strides = tuple(int(s) for s in got["strides"].split(","))
        norm = json.loads(got["normalisation"])
        contract = Contract(
            image_size=int(got["image_size"]),
            channels=got["channels"],
            channel_order=tuple(got["channel_order"].split(",")),
            depth_scale=float(norm["depth_scale_m"]),
            depth_clip=float(norm["depth_clip"]),
            pad_value=float(norm["pad_value"]),
            class_names=tuple(json.loads(got["class_names"])),
            strides=strides,
            decode=json.loads(got["decode"]),
            source={
                k: got.get(k, "")
                for k in (
                    "experiment",
                    "checkpoint",
                    "checkpoint_step",
                    "jgrasp_version",
                    "git_commit",
                    "train_git_commit",
                )
            },
            prior_file=got.get("prior_file", ""),
            prior_sha256=got.get("prior_sha256", ""),
        )
    except (ValueError, KeyError, TypeError) as e:
        raise ContractError(
            f"{path}: unreadable contract metadata ({type(e).__name__}: {e})"
        ) from e
    if contract.strides != tuple(grid.STRIDES):
        raise ContractError(
            f"{path}: head strides {contract.strides}, this jgrasp decodes {grid.STRIDES}"
        )
    if data_config.CHANNEL_SETS.get(contract.channels) != contract.channel_order:
        raise ContractError(
            f"{path}: channel set {contract.channels!r} with order {contract.channel_order} "
            "is not one this jgrasp builds (data_pipeline.config.CHANNEL_SETS)"
        )
    missing_decode = sorted(set(_DECODE_FIELDS) - set(contract.decode))
    if missing_decode:
        raise ContractError(f"{path}: decode settings lack {missing_decode}")
    if contract.channels == "full" and not (contract.prior_file and contract.prior_sha256):
        raise ContractError(
            f"{path}: a channels='full' model must name its grasp-prior file and digest"
        )
    return contract


# --------------------------------------------------------------------------- the grasp prior


def prior_digest(prior: np.ndarray) -> str:
    """SHA-256 of a prior table's float32 values and shape."""
    prior = np.ascontiguousarray(prior, np.float32)
    return hashlib.sha256(str(prior.shape).encode() + prior.tobytes()).hexdigest()


def read_prior(contract: Contract, model_path: str) -> np.ndarray | None:
    """The prior side file named by ``contract`` (beside ``model_path``), digest-checked.

    ``None`` when the contract's channels use no prior.
    """
    if contract.channels != "full":
        return None
    path = os.path.join(os.path.dirname(os.path.abspath(model_path)), contract.prior_file)
    if not os.path.isfile(path):
        raise ContractError(
            f"{path}: grasp-prior file of {model_path} is missing (it must travel with the model)"
        )
    try:
        prior = features.load_grasp_prior(path)
    except UserError as e:
        raise ContractError(str(e)) from e
    if prior_digest(prior) != contract.prior_sha256:
        raise ContractError(
            f"{path}: grasp prior does not match the digest in {model_path} "
            "(another model's prior?)"
        )
    return prior
