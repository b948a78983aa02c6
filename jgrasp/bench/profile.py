"""Where the train step's time goes, by kind of op: ``python -m jgrasp.bench.profile``.

For each ``--variants`` network at ``--size`` px, the step is built and
compiled exactly as :func:`jgrasp.bench.train.throughput` builds it (what
``make bench-train`` times), then:

1. ``--steps`` steps are timed without the profiler (ms/step as the train
   benchmark reports it), and ``--steps`` more under ``jax.profiler.trace``;
2. the trace is read back (``jax.profiler.ProfileData``): XLA:CPU records one
   event per executed thunk (an HLO instruction: a fusion, a convolution, a
   copy...) on the thread that ran it, its completion as an ``end: <name>``
   event (later than the event's own end for the asynchronous convolution and
   dot thunks). A copy or loop fusion runs inside its own event; its ``end:``
   comes when the executor gets round to it, up to tens of ms later on a busy
   pool, so those keep their own event's end (:func:`synchronous_ops`);
3. each thunk is given a category from the compiled HLO
   (``compiled.as_text()``, :class:`Categoriser`), and the traced wall time is
   split among the categories (:func:`attribute`): at every instant the time
   is shared equally by the thunks running then (XLA:CPU runs independent
   thunks concurrently), and the time when none runs is ``host`` (the step's
   wall time minus its device-op time: dispatch, argument handling, waiting).
   So the categories sum to the traced wall time; ``thread_ms`` in the JSON is
   the plain sum of thunk durations, which exceeds it where thunks overlap.

Categories (a thunk is the first of these that fits):

* ``conv_fwd`` / ``conv_bwd_data`` / ``conv_bwd_weights``: a thunk holding a
  convolution (XLA's ``convolution``, a 1x1 convolution XLA rewrote to a
  ``dot``, or the oneDNN custom calls). Backward if JAX named it
  ``transpose(jvp(...))``; backward-weights if its output has the dimensions
  of the kernel parameter of its module (``ParamLayout``). XLA drops the
  metadata of those it hands to XNNPACK (most weight gradients): one of those
  is backward-weights if its output has the dims of a kernel of the model;
* ``attention``: the other ops of the channel / spatial attention and
  context compensation blocks, forward and backward (the native library's Eq. 11
  custom calls among them);
* ``groupnorm``: GroupNorm (modules ``norm`` / ``*_norm``, or the native
  library's GroupNorm custom calls), forward and backward, with the activation
  fused into its normalisation;
* ``loss``: the loss and its gradient (differentiated, outside the model);
* ``other``: the rest of the model, forward and backward (activations,
  residual adds, concatenations, resampling, the head);
* ``layout``: copies and transposes with no ``op_name``: what XLA's layout
  assignment inserts (operands of convolutions in the layouts their kernels
  want, copies of the donated state);
* ``optimizer``: what is not differentiated: the AdamW update, gradient
  clip, EMA, the logged metrics;
* ``unmapped``: an event of the step whose name is not an instruction of its
  HLO (reported, never silently folded into another category).

A fusion takes the category most of its instructions come from (the
``op_name`` metadata JAX gives each), a convolution category if it holds one;
one whose instructions all lack metadata and compute something (a pooling
window), the category of the nearest instruction it feeds or is fed by.

Also reported: the step's FLOPs (XLA's ``cost_analysis`` of the compiled
step; of the step on XLA's kernels where they are the native library's
custom calls, which XLA does not count) per second of untraced wall time, against
this machine's float32 and bfloat16 matmul rates measured in the same run
(``jnp.matmul`` of two ``--matmul-size`` squares, best of 3).

Prints a table per variant with the CPU (``jgrasp.bench.results.start``: model,
vector flags, oneDNN ISA) and the thread settings; writes
``runs/bench/profile.json``. Profiling adds overhead and a shared machine adds
noise: compare ``traced_step_ms`` with ``step_ms`` and report the load.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import glob
import math
import os
import re
import tempfile
import time

import jax
import jax.numpy as jnp

from jgrasp.bench import results as bench_results
from jgrasp.bench import train as bench_train
from jgrasp.core.errors import UserError
from jgrasp.ops import conv as conv_lib
from jgrasp.ops import kernels as kernels_lib
from jgrasp.ops.native import library as native_library
from jgrasp.train.loop import TrainProgram

CATEGORIES = (
    "conv_fwd",
    "conv_bwd_data",
    "conv_bwd_weights",
    "groupnorm",
    "attention",
    "loss",
    "other",
    "layout",
    "optimizer",
    "unmapped",
    "host",
)
CONV_CATEGORIES = CATEGORIES[:3]
LABELS = {
    "conv_fwd": "convolutions, forward",
    "conv_bwd_data": "convolutions, backward-data",
    "conv_bwd_weights": "convolutions, backward-weights",
    "groupnorm": "GroupNorm (fwd + bwd)",
    "attention": "attention blocks, convs aside (fwd + bwd)",
    "loss": "loss (fwd + bwd)",
    "other": "other model ops / fusions (fwd + bwd)",
    "layout": "copies / transposes XLA inserted",
    "optimizer": "optimizer update, EMA, metrics",
    "unmapped": "unmapped device events",
    "host": "host (wall minus device ops)",
}

# The native library's custom calls: oneDNN's convolutions, the fused GroupNorm and Eq. 11's
# window aggregation.
_NATIVE_CATEGORY = {
    "fwd": "conv_fwd",
    "bwd_data": "conv_bwd_data",
    "bwd_weights": "conv_bwd_weights",
    "group_norm_fwd": "groupnorm",
    "group_norm_bwd": "groupnorm",
    "local_attention_fwd": "attention",
    "local_attention_bwd": "attention",
}
_NATIVE = {target: _NATIVE_CATEGORY[kind] for kind, (target, _) in native_library.TARGETS.items()}
# Thunks that run other thunks: their own time is what their body thunks leave.
_CONTAINERS = frozenset({"while", "conditional", "call"})
# Instructions that compute nothing: left out of a fusion's vote.
_INERT = frozenset({"parameter", "constant", "get-tuple-element", "tuple", "bitcast"})
# What a metadata-less thunk of only these does is move data (layout assignment's copies).
_LAYOUT = frozenset({"copy", "transpose", "reshape", "broadcast", "slice", "concatenate", "pad"})
_ATTENTION = re.compile(r"/(channel_att|spatial_att|context)\d+(/|$)")
_NORM = re.compile(r"/(\w+_)?norm(/|$)")
_MODEL_SCOPE = re.compile(r"jvp\((\w+)\)+/(.*)$")


# --------------------------------------------------------------------------------------------
# The compiled HLO


@dataclasses.dataclass(frozen=True)
class Instruction:
    """One instruction of ``compiled.as_text()``: its result dims (the first array of its
    shape), opcode, operands (instruction names), the computations it calls (``calls=`` /
    ``body=``...; not a reduction's ``to_apply=``), ``op_name`` metadata (``""`` where XLA
    dropped it) and custom-call target."""

    name: str
    dims: tuple[int, ...]
    opcode: str
    operands: tuple[str, ...]
    called: tuple[str, ...]
    op_name: str
    target: str
    kind: str = ""  # a fusion's kind (``kLoop``, ``kCustom``, ...)


_HEADER = re.compile(r"^(?:ENTRY\s+)?%([\w.\-]+)\s.*\{\s*$")
_INSTRUCTION = re.compile(r"^\s*(?:ROOT\s+)?%([\w.\-]+)\s*=\s*(.*)$")
_OPCODE = re.compile(r"\s*([a-z][\w\-]*)\(")
_ARRAY = re.compile(r"[a-z]\w*\[([\d,]*)\]")
_CALLED = re.compile(
    r"\b(?:calls|body|condition|branch_computations|true_computation|false_computation)="
    r"\{?(%[\w.\-]+(?:,\s*%[\w.\-]+)*)\}?"
)
_OP_NAME = re.compile(r'op_name="([^"]*)"')
_KIND = re.compile(r"\bkind=(k\w+)")
_TARGET = re.compile(r'custom_call_target="([^"]*)"')


def _split_parens(text: str) -> tuple[str, str]:
    """``"(a, (b)) rest"`` -> (``"(a, (b))"``, ``" rest"``): the balanced group ``text`` opens."""
    depth = 0
    for i, ch in enumerate(text):
        depth += {"(": 1, ")": -1}.get(ch, 0)
        if depth == 0:
            return text[: i + 1], text[i + 1 :]
    return text, ""


def _split_shape(text: str) -> tuple[str, str]:
    """``"(f32[2]{0}, s32[]) fusion(...)..."`` -> (shape text, the rest)."""
    if not text.startswith("("):
        shape, _, rest = text.partition(" ")
        return shape, rest
    return _split_parens(text)


def parse_hlo(text: str) -> tuple[dict[str, Instruction], dict[str, list[str]]]:
    """``compiled.as_text()`` -> (instructions by name, instruction names by computation).

    Names are unique in an HLO module, and XLA:CPU names each thunk after its instruction.
    """
    instructions: dict[str, Instruction] = {}
    computations: dict[str, list[str]] = {}
    current = None
    for line in text.splitlines():
        m = _INSTRUCTION.match(line)
        if m is None:
            h = _HEADER.match(line)
            if h is not None:
                current = computations.setdefault(h.group(1), [])
            continue
        name, rest = m.groups()
        shape, rest = _split_shape(rest)
        op = _OPCODE.match(rest)
        if op is None:
            continue
        array = _ARRAY.search(shape)
        dims = tuple(int(d) for d in array.group(1).split(",") if d) if array else ()
        operands, rest = _split_parens(rest[op.end() - 1 :])
        called = tuple(
            c.strip().lstrip("%") for group in _CALLED.findall(rest) for c in group.split(",")
        )
        op_name = _OP_NAME.search(rest)
        target = _TARGET.search(rest)
        kind = _KIND.search(rest)
        instructions[name] = Instruction(
            name,
            dims,
            op.group(1),
            tuple(re.findall(r"%([\w.\-]+)", operands)),
            called,
            op_name.group(1) if op_name else "",
            target.group(1) if target else "",
            kind.group(1) if kind else "",
        )
        if current is not None:
            current.append(name)
    return instructions, computations


def module_name(hlo_text: str) -> str:
    """The HLO module's name (``HloModule <name>, ...``), which the trace's events carry."""
    m = re.match(r"HloModule\s+([\w.\-]+)", hlo_text)
    if m is None:
        raise ValueError("not an HLO module's text: no 'HloModule <name>' header")
    return m.group(1)


def kernel_dims(layout) -> dict[str, tuple[int, ...]]:
    """``"backbone/stem_conv"`` -> the dims of its ``kernel`` parameter, from a
    :class:`~jgrasp.train.layout.ParamLayout`."""
    tree = jax.tree.unflatten(layout.treedef, list(range(len(layout.shapes))))
    out = {}
    for path, index in jax.tree_util.tree_flatten_with_path(tree)[0]:
        keys = [str(getattr(k, "key", k)) for k in path]
        if keys[-1] == "kernel":
            out["/".join(keys[:-1])] = tuple(layout.shapes[index])
    return out


def _significant(dims) -> list[int]:
    return sorted(d for d in dims if d != 1)


class Categoriser:
    """Maps the step's HLO instructions (thunks) to :data:`CATEGORIES`.

    ``kernels``: :func:`kernel_dims` of the model, to tell a backward-weights
    convolution (its output has the kernel's dims) from a backward-data one.

    XLA drops the metadata of the convolutions (and 1x1 convolutions as dots)
    it hands to XNNPACK in a ``__ynn_fusion``: where measured, the weight
    gradients. Such a one counts as backward-weights if its output has the dims
    of a kernel of the model (``nameless_convs``). ``unresolved_convs`` are the
    convolutions left to a guess: backward ones with no kernel to compare to
    (counted as backward-data), nameless ones with no kernel's dims (direction
    from the nearest instruction that names a convolution).
    """

    def __init__(self, hlo_text: str, kernels: dict[str, tuple[int, ...]]):
        self.instructions, self.computations = parse_hlo(hlo_text)
        self.kernels = kernels
        # Convolution kernels (HWIO): a dense layer's 2-D kernel is no convolution's gradient.
        self.kernel_dims = {tuple(_significant(k)) for k in kernels.values() if len(k) == 4}
        self.users: dict[str, list[str]] = collections.defaultdict(list)
        for inst in self.instructions.values():
            for operand in inst.operands:
                self.users[operand].append(inst.name)
        self.unresolved_convs: set[str] = set()
        self.nameless_convs: set[str] = set()
        self._cache: dict[str, str] = {}

    def is_container(self, name: str) -> bool:
        inst = self.instructions.get(name)
        return inst is not None and inst.opcode in _CONTAINERS

    def category(self, name: str) -> str:
        """The category of the thunk of instruction ``name`` (``"unmapped"`` if not in the HLO)."""
        if name not in self._cache:
            inst = self.instructions.get(name)
            self._cache[name] = "unmapped" if inst is None else self._of(inst)
        return self._cache[name]

    def _of(self, inst: Instruction) -> str:
        if inst.opcode in _CONTAINERS:
            return self._leaf(inst.op_name) or "other"
        leaves = [inst] + (self._fused(inst) if inst.opcode == "fusion" else [])
        votes = collections.Counter()
        leaves = [leaf for leaf in leaves if leaf.opcode not in _INERT and leaf.opcode != "fusion"]
        for leaf in leaves:
            conv_category = self._conv(leaf, inst)
            if conv_category:
                return conv_category
            category = self._leaf(leaf.op_name)
            if category:
                votes[category] += 1
        if not votes:
            if all(leaf.opcode in _LAYOUT for leaf in leaves):
                return "layout"
            # Computes, but XLA dropped its metadata: the nearest named op's category.
            return self._leaf(self._nearby_op_name(inst)) or "other"
        top = max(votes.values())
        return next(c for c in CATEGORIES if votes[c] == top)

    def op_name(self, name: str) -> str:
        """The ``op_name`` of thunk ``name``, or of the first of its fused instructions with one."""
        inst = self.instructions.get(name)
        if inst is None:
            return ""
        for leaf in [inst] + (self._fused(inst) if inst.opcode == "fusion" else []):
            if "/" in leaf.op_name:
                return leaf.op_name
        return ""

    def _fused(self, inst: Instruction) -> list[Instruction]:
        out = []
        for computation in inst.called:
            for name in self.computations.get(computation, ()):
                leaf = self.instructions[name]
                out.append(leaf)
                if leaf.opcode == "fusion":
                    out.extend(self._fused(leaf))
        return out

    def _nearby_op_name(self, inst: Instruction, want: str = "", depth: int = 3) -> str:
        """The ``op_name`` (holding ``want``) of the nearest instruction around the thunk
        ``inst``: its users first, then its operands, breadth first to ``depth`` hops."""
        seen, frontier = {inst.name}, [inst.name]
        for _ in range(depth):
            nxt = []
            for name in frontier:
                nxt += [n for n in self.users.get(name, ()) if n not in seen]
                nxt += [n for n in self.instructions[name].operands if n not in seen]
            for name in nxt:
                seen.add(name)
                other = self.instructions.get(name)
                if other is None:
                    continue
                for leaf in [other] + (self._fused(other) if other.opcode == "fusion" else []):
                    if "/" in leaf.op_name and want in leaf.op_name:
                        return leaf.op_name
            frontier = [n for n in nxt if n in self.instructions]
        return ""

    def _conv(self, leaf: Instruction, thunk: Instruction) -> str | None:
        if leaf.opcode == "custom-call":
            return _NATIVE.get(leaf.target)
        if leaf.opcode not in ("convolution", "dot"):
            return None
        shape = tuple(_significant(leaf.dims))
        if leaf.op_name:
            if leaf.opcode == "dot" and not leaf.op_name.endswith("/conv_general_dilated"):
                return None  # a dense layer's matmul, not a 1x1 convolution XLA rewrote
            if "transpose(" not in leaf.op_name:
                return "conv_fwd"
            kernel = self._kernel_of(leaf.op_name)
            if kernel is None:
                self.unresolved_convs.add(leaf.name)
                return "conv_bwd_data"
            return "conv_bwd_weights" if shape == tuple(_significant(kernel)) else "conv_bwd_data"
        # No metadata: what XLA handed to XNNPACK (a __ynn_fusion).
        if shape in self.kernel_dims:
            self.nameless_convs.add(leaf.name)
            return "conv_bwd_weights"
        if leaf.opcode == "dot":
            return None
        self.unresolved_convs.add(leaf.name)
        op_name = self._nearby_op_name(thunk, "conv_general_dilated")
        return "conv_bwd_data" if "transpose(" in op_name else "conv_fwd"

    def _kernel_of(self, op_name: str) -> tuple[int, ...] | None:
        m = _MODEL_SCOPE.search(op_name)
        if m is None:
            return None
        parts = m.group(2).split("/")[:-1]  # the last part names the primitive
        for n in range(len(parts), 0, -1):
            kernel = self.kernels.get("/".join(parts[:n]))
            if kernel is not None:
                return kernel
        return None

    @staticmethod
    def _leaf(op_name: str) -> str | None:
        """The category of an instruction with this ``op_name``; ``None`` without one."""
        if "/" not in op_name:
            return None  # no metadata, or a parameter's / reducer's bare name
        if "jvp(" not in op_name:
            return "optimizer"
        if "jvp()" in op_name:
            return "loss"
        if _ATTENTION.search(op_name):
            return "attention"
        if _NORM.search(op_name):
            return "groupnorm"
        return "other"


# --------------------------------------------------------------------------------------------
# The trace


@dataclasses.dataclass(frozen=True)
class Op:
    """One executed thunk: ``[start_ns, end_ns]`` (to its ``end:`` event), on ``thread``."""

    name: str
    start_ns: float
    end_ns: float
    thread: str


def synchronous_ops(instructions: dict[str, Instruction]) -> frozenset[str]:
    """The thunks that finish inside their own trace event: copies and loop fusions.

    Measured on the ``n`` step at 320 px: with these ending at their own event the categories
    still add up to the traced wall time within 6-12 ms (the rest is ``host``), so at most that
    much of their work (a loop fusion XLA splits over the pool's threads) lies outside their
    events."""
    return frozenset(
        name
        for name, inst in instructions.items()
        if inst.opcode == "copy" or (inst.opcode == "fusion" and inst.kind == "kLoop")
    )


def read_ops(trace_dir: str, module: str, synchronous: frozenset[str] = frozenset()) -> list[Op]:
    """The thunks of HLO module ``module`` in the trace ``jax.profiler.trace`` wrote to
    ``trace_dir``; those in ``synchronous`` end with their own event, the others at their
    ``end:`` event where it is later."""
    files = glob.glob(os.path.join(trace_dir, "**", "*.xplane.pb"), recursive=True)
    if len(files) != 1:
        raise RuntimeError(f"expected one .xplane.pb under {trace_dir}, found {files}")
    profile = jax.profiler.ProfileData.from_file(files[0])
    # An asynchronous thunk's "end:" event can be on another thread than its start.
    starts, ends = [], {}
    for plane in profile.planes:
        for line in plane.lines:
            for event in line.events:
                stats = dict(event.stats)
                if event.name.startswith("end: ") and "_c" in stats:
                    ends[stats["_c"]] = event.start_ns + event.duration_ns
                elif stats.get("hlo_module") == module and "hlo_op" in stats:
                    starts.append((stats["hlo_op"], event, stats.get("_p"), line.name))
    return [
        Op(
            name,
            e.start_ns,
            end_ns(name, e.start_ns + e.duration_ns, ends.get(flow), synchronous),
            thread,
        )
        for name, e, flow, thread in starts
    ]


def end_ns(name: str, event_end: float, completion: float | None, synchronous) -> float:
    """When thunk ``name`` ended: its own event's end, or its ``end:`` event's (``completion``)
    where that is later and the thunk is not in ``synchronous``."""
    if name in synchronous or completion is None:
        return event_end
    return max(event_end, completion)


def attribute(ops: list[Op], categories: list[str], containers: list[bool]) -> dict[str, float]:
    """Nanoseconds of wall time per category: each instant shared equally by the ops running
    then; a container (a while loop) only gets the instants when none of the others runs."""
    points = []
    for i, op in enumerate(ops):
        points.append((op.start_ns, 1, i))
        points.append((op.end_ns, -1, i))
    points.sort(key=lambda p: (p[0], p[1]))
    out = collections.defaultdict(float)
    active: set[int] = set()
    last = None
    for t, kind, i in points:
        if active and last is not None and t > last:
            leaves = [j for j in active if not containers[j]] or list(active)
            share = (t - last) / len(leaves)
            for j in leaves:
                out[categories[j]] += share
        last = t
        if kind > 0:
            active.add(i)
        else:
            active.discard(i)
    return dict(out)


# --------------------------------------------------------------------------------------------
# Running it


def matmul_gflops(dtype, size: int, repeats: int = 3) -> float:
    """GFLOP/s of ``jnp.matmul`` of two ``size`` x ``size`` ``dtype`` matrices, best of
    ``repeats`` (after one compile-and-run)."""
    ka, kb = jax.random.split(jax.random.key(0))
    a = jax.random.normal(ka, (size, size), jnp.float32).astype(dtype)
    b = jax.random.normal(kb, (size, size), jnp.float32).astype(dtype)
    f = jax.jit(jnp.matmul)
    jax.block_until_ready(f(a, b))
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(a, b))
        best = min(best, time.perf_counter() - t0)
    return 2.0 * size**3 / best / 1e9


def _flops(compiled) -> float:
    cost = compiled.cost_analysis()
    if isinstance(cost, (list, tuple)):  # older JAX: one dict per device program
        cost = cost[0]
    return float(cost.get("flops", 0.0)) if cost else 0.0


def profile_config(
    variant: str,
    size: int,
    batch: int,
    conv_impl: str,
    norm_impl: str,
    conv_precision: str = "float32",
):
    """:func:`jgrasp.bench.train.bench_config`'s config (what ``make bench-train`` times), with
    ``model.conv_impl``, ``norm_impl`` and ``conv_precision`` set where the model has the
    fields."""
    config = bench_train.bench_config(variant, size, batch, 1000)
    set_kernels(config, conv_impl=conv_impl, norm_impl=norm_impl, conv_precision=conv_precision)
    return config


# What an older checkout's config without the field runs.
_WITHOUT_FIELD = {"conv_impl": "xla", "norm_impl": "xla", "conv_precision": "float32"}


def set_kernels(config, **impls: str) -> None:
    """Sets ``config.model.<field>`` for each ``field=impl``; an older checkout's config without
    the field only accepts what it runs (:data:`_WITHOUT_FIELD`)."""
    for field, impl in impls.items():
        if field in config.model:
            config.model[field] = impl
        elif impl != _WITHOUT_FIELD[field]:
            raise UserError(f"{field}={impl}: this model config has no {field} field")


def profile_step(config, steps: int, top_thunks: int = 20) -> dict:
    """Times ``steps`` steps of ``config``'s train step, traces ``steps`` more and splits their
    wall time by category. Returns ms per step (``categories_ms``), shares, FLOPs, and the
    ``top_thunks`` longest thunks (ms/step from start to completion, ``op_name``)."""
    out = bench_train.compile_time(config)
    fn, state, batch, key = out["compiled"], out["state"], out["batch"], out["key"]
    hlo_text = fn.as_text()
    state, metrics = fn(state, batch, key)
    jax.block_until_ready(metrics)

    def run():
        nonlocal state, metrics
        t0 = time.perf_counter()
        for _ in range(steps):
            state, metrics = fn(state, batch, key)
        jax.block_until_ready(metrics)
        return time.perf_counter() - t0

    wall = run()
    categoriser = Categoriser(hlo_text, kernel_dims(TrainProgram.create(config).layout))
    with tempfile.TemporaryDirectory(prefix="jgrasp-profile-") as trace_dir:
        with jax.profiler.trace(trace_dir):
            traced = run()
        ops = read_ops(trace_dir, module_name(hlo_text), synchronous_ops(categoriser.instructions))
    if not ops:
        raise RuntimeError("the profiler trace holds no events of the train step")

    categories = [categoriser.category(op.name) for op in ops]
    containers = [categoriser.is_container(op.name) for op in ops]
    device_ns = attribute(ops, categories, containers)
    per_step = {c: device_ns.get(c, 0.0) / 1e6 / steps for c in CATEGORIES if c != "host"}
    traced_ms = traced * 1e3 / steps
    per_step["host"] = max(traced_ms - sum(per_step.values()), 0.0)
    total = sum(per_step.values())
    thread_ms, by_thunk = collections.defaultdict(float), collections.defaultdict(float)
    for op, c in zip(ops, categories, strict=True):
        thread_ms[c] += (op.end_ns - op.start_ns) / 1e6 / steps
        by_thunk[op.name] += (op.end_ns - op.start_ns) / 1e6 / steps
    top = sorted(by_thunk.items(), key=lambda kv: -kv[1])[:top_thunks]
    flops = _flops(fn)
    if (
        "conv_impl" in config.model
        and kernels_lib.resolve(config.model.conv_impl, config.model.get("norm_impl", "xla"))
        != kernels_lib.Kernels()
    ):
        # XLA counts no FLOPs in custom calls (the native kernels): count those of the step on
        # XLA's kernels, the same arithmetic.
        xla_config = config.copy_and_resolve_references()
        set_kernels(xla_config, conv_impl="xla", norm_impl="xla")
        flops = _flops(bench_train.compile_time(xla_config)["compiled"])
    return {
        "step_ms": wall * 1e3 / steps,
        "traced_step_ms": traced_ms,
        "categories_ms": per_step,
        "shares_pct": {c: 100.0 * v / total for c, v in per_step.items()},
        "thread_ms": dict(thread_ms),
        "events_per_step": len(ops) / steps,
        "thunks_per_step": {
            c: n / steps for c, n in sorted(collections.Counter(categories).items())
        },
        "unmapped_ops": sorted({n for n in by_thunk if categoriser.category(n) == "unmapped"}),
        "unresolved_backward_convs": sorted(categoriser.unresolved_convs),
        "convs_without_metadata": len(categoriser.nameless_convs),
        "threads_with_ops": len({op.thread for op in ops}),
        "top_thunks": [
            {
                "name": n,
                "category": categoriser.category(n),
                "ms": ms,
                "op_name": categoriser.op_name(n),
            }
            for n, ms in top
        ],
        "flops_per_step": flops,
        "gflops_per_s": flops / (wall / steps) / 1e9,
    }


def thread_settings() -> dict:
    """The CPUs this process may use and the environment that sets XLA:CPU's threads."""
    env = ("XLA_FLAGS", "OMP_NUM_THREADS", "TF_NUM_INTRAOP_THREADS", "TF_NUM_INTEROP_THREADS")
    return {
        "affinity_cpus": len(os.sched_getaffinity(0)),
        "jax_devices": [str(d) for d in jax.devices()],
        **{k: os.environ.get(k, "") for k in env},
    }


def print_table(name: str, r: dict) -> None:
    print(
        f"{name}: {r['step_ms']:.1f} ms/step untraced, {r['traced_step_ms']:.1f} ms/step traced, "
        f"{r['events_per_step']:.0f} thunks/step on {r['threads_with_ops']} threads"
    )
    print(f"  {'category':<46} {'ms/step':>9} {'share %':>8}")
    for c in CATEGORIES:
        ms = r["categories_ms"][c]
        if c == "unmapped" and ms == 0.0:
            continue
        print(f"  {LABELS[c]:<46} {ms:>9.1f} {r['shares_pct'][c]:>8.1f}")
    if r["unmapped_ops"]:
        print(f"  unmapped events: {', '.join(r['unmapped_ops'][:10])}")
    if r["unresolved_backward_convs"]:
        print(
            "  backward convolutions counted as backward-data for want of a kernel: "
            f"{', '.join(r['unresolved_backward_convs'][:10])}"
        )
    print(
        f"  {r['flops_per_step'] / 1e9:.2f} GFLOP/step (XLA cost analysis): "
        f"{r['gflops_per_s']:.1f} GFLOP/s at the untraced step time"
    )


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--variants", nargs="+", default=["n", "s"])
    parser.add_argument("--size", type=int, default=320)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--steps", type=int, default=3, help="timed steps, and traced steps")
    parser.add_argument(
        "--conv-impl",
        choices=kernels_lib.CONV_IMPLS,
        default="auto",
        help="config.model.conv_impl of the profiled step (default: the model's default)",
    )
    parser.add_argument(
        "--norm-impl",
        choices=kernels_lib.NORM_IMPLS,
        default="auto",
        help="config.model.norm_impl of the profiled step (default: the model's default)",
    )
    parser.add_argument(
        "--conv-precision",
        choices=conv_lib.CONV_PRECISIONS,
        default="float32",
        help="config.model.conv_precision of the profiled step",
    )
    parser.add_argument("--matmul-size", type=int, default=2048, help="side of the peak matmul")
    parser.add_argument("--out", default="runs/bench/profile.json")
    args = parser.parse_args(argv)
    results = bench_results.start(threads=thread_settings())  # prints the CPU line
    print(f"threads: {results['threads']}")
    peak = {
        "float32": matmul_gflops(jnp.float32, args.matmul_size),
        "bfloat16": matmul_gflops(jnp.bfloat16, args.matmul_size),
    }
    results["matmul_gflops"] = peak
    print(
        f"{args.matmul_size}^2 matmul: float32 {peak['float32']:.1f} GFLOP/s, "
        f"bfloat16 {peak['bfloat16']:.1f} GFLOP/s"
    )
    for variant in args.variants:
        config = profile_config(
            variant, args.size, args.batch, args.conv_impl, args.norm_impl, args.conv_precision
        )
        r = profile_step(config, args.steps)
        dtype = str(config.model.compute_dtype)
        r["compute_dtype"] = dtype
        r["conv_impl"], r["norm_impl"] = args.conv_impl, args.norm_impl
        r["conv_precision"] = args.conv_precision
        r["fraction_of_matmul_peak"] = r["gflops_per_s"] / peak.get(dtype, peak["float32"])
        name = f"{variant}@{args.size}"
        results[name] = r
        kernels = (
            f"conv_impl={args.conv_impl}, norm_impl={args.norm_impl}, "
            f"conv_precision={args.conv_precision}"
        )
        print_table(f"{name}, batch {args.batch}, {dtype}, {kernels}", r)
        print(f"  {100 * r['fraction_of_matmul_peak']:.1f} % of the {dtype} matmul rate")
    return bench_results.finish(results, args.out)


if __name__ == "__main__":
    main()
