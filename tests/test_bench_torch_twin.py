"""The PyTorch twin (jgrasp.bench.torch_twin) computes what our model, loss and train step compute.

Same weights (converted from our init), same batch: same head outputs, attention maps, loss terms,
gradients of every parameter, and the same parameters and EMA after a few optimiser steps. A tiny
config (64 px, width 0.125) with every paper module on keeps it in seconds.

Tolerances, float32: both sides sum convolutions and GroupNorm statistics in other orders (flax's
GroupNorm also takes the variance as E[x²] − E[x]²), through ~60 layers, so elements differ by a
few float32 roundings of the tensor's scale. Measured at this size: forward outputs ≤ 1e-5 of
their largest value, gradients ≤ 1e-4, loss terms ≤ 1e-6 relative but the angle term's (1 − cos of
small angles) 1.5e-5. The bounds sit 2-10x above
(``FORWARD_TOL`` 1e-4, ``GRAD_TOL`` 1e-3, ``LOSS_RTOL`` 3e-5), and a real mismatch, a
transposed kernel for one, is off by O(1) (``test_a_transposed_kernel_is_caught``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import traverse_util

torch = pytest.importorskip(
    "torch",
    reason="torch not installed: the PyTorch twin parity test needs `pip install -e .[bench]`",
)

from jgrasp.bench import train as bench_train  # noqa: E402
from jgrasp.bench.torch_twin import convert, step  # noqa: E402
from jgrasp.bench.torch_twin.loss import TotalLossTwin  # noqa: E402
from jgrasp.bench.torch_twin.model import GraspDetectorTwin  # noqa: E402
from jgrasp.model import config as model_config  # noqa: E402
from jgrasp.model import detector  # noqa: E402
from jgrasp.train import compiler_options, losses  # noqa: E402
from jgrasp.train import state as state_lib  # noqa: E402
from jgrasp.train import step as step_lib  # noqa: E402
from jgrasp.train.layout import ParamLayout  # noqa: E402
from jgrasp.train.loop import TrainProgram, num_train_steps  # noqa: E402

SIZE = 64
FORWARD_TOL = 1e-4  # max |ours − twin| / max |ours|, head outputs and attention maps
GRAD_TOL = 1e-3  # the same, per parameter's gradient
LOSS_RTOL = 3e-5  # float32 sums over B·P locations; 1 − cos of small angles loses digits


def tiny_config(**model_overrides):
    config = bench_train.bench_config("n", SIZE, 2, 10, fast_compile=True)
    config.model.width_multiple = 0.125  # widths 8 ... 128, neck 32, 40, 56
    config.loss.object_centre_weight = 0.3  # off by default: on here so the twin's term is checked
    for name, value in model_overrides.items():
        config.model[name] = value
    assert all(config.model[name] for name in model_config.PAPER_MODULES)
    return config


def scaled_error(ours, twin) -> float:
    ours, twin = np.asarray(ours, np.float64), np.asarray(twin, np.float64)
    assert ours.shape == twin.shape
    return float(np.abs(ours - twin).max() / max(np.abs(ours).max(), 1e-30))


def break_symmetry(params, seed: int):
    """Our init with Eq. 8's α, Eq. 10's γ, Eq. 11's β and Eq. 12's ω logits moved off their equal
    initial values: at init γx = γy and ω is uniform, so swapped image axes in Eq. 10 or a
    reversed rotation bank in Eq. 12 would give the same forward pass."""
    rng = np.random.default_rng(seed)
    flat = traverse_util.flatten_dict(params)
    for path, value in flat.items():
        if path[-1].startswith(("alpha", "gamma_", "beta", "omega_logits")):
            flat[path] = value + rng.normal(0.0, 0.3, np.shape(value)).astype(np.float32)
    return traverse_util.unflatten_dict(flat)


def twin_of(config, params):
    twin = GraspDetectorTwin(config.model, config.data.num_classes, 6)
    convert.load_params(twin, params)
    return twin


@pytest.fixture(scope="module")
def case():
    """Our forward, loss and gradients (the train step's ``make_loss_fn``) and the twin's."""
    config = tiny_config()
    batch = bench_train.synthetic_batch(config, np.random.default_rng(0))
    model = detector.build_model(config.model, config.data.num_classes)
    params = jax.jit(model.init)(jax.random.key(0), jnp.zeros((1, SIZE, SIZE, 6)))["params"]
    params = break_symmetry(params, 0)
    raw, aux = jax.jit(model.apply)({"params": params}, batch["image"])
    layout = ParamLayout.from_tree(params)
    forward = step_lib.make_loss_fn(model, losses.total_loss, config.loss, layout)
    weights = {k: jnp.float32(v) for k, v in state_lib.loss_weight_fields(config.loss).items()}
    grad_fn = jax.jit(
        jax.value_and_grad(forward, has_aux=True),
        compiler_options=compiler_options.of_config(config.train),  # fast_compile
    )
    (_, terms), grads = grad_fn(layout.ravel(params), weights, batch, jax.random.key(1))

    twin = twin_of(config, params)
    inputs = step.to_torch(batch)
    t_raw, t_aux = twin(inputs["image"])
    t_loss, t_terms = TotalLossTwin(config.loss, SIZE)(t_raw, t_aux, inputs["targets"])
    t_loss.backward()
    return {
        "config": config,
        "params": params,
        "batch": batch,
        "ours": (raw, aux, terms, convert.to_state_dict(layout.unravel(grads))),
        "twin": (
            t_raw.detach(),
            {k: v.detach() for k, v in t_aux.items()},
            {k: v.detach() for k, v in t_terms.items()},
            dict(twin.named_parameters()),
        ),
    }


def test_head_outputs_and_attention_maps_match(case):
    raw, aux, _, _ = case["ours"]
    t_raw, t_aux, _, _ = case["twin"]
    assert t_raw.shape == (2, 64 + 16 + 4, 5 + 9) and t_raw.dtype == torch.float32
    assert scaled_error(raw, t_raw) < FORWARD_TOL
    for name in ("attention", "attention_logits"):
        assert scaled_error(aux[name], t_aux[name]) < FORWARD_TOL, name


def test_loss_terms_match(case):
    _, _, terms, _ = case["ours"]
    _, _, t_terms, _ = case["twin"]
    assert set(t_terms) == set(terms)
    assert float(terms["num_pos"]) > 0 and float(terms["att"]) > 0  # every term is exercised
    assert float(terms["object"]) > 0 and case["config"].loss.object_centre_weight > 0
    for name, value in terms.items():
        np.testing.assert_allclose(
            float(t_terms[name]), float(value), rtol=LOSS_RTOL, atol=1e-7, err_msg=name
        )


def test_every_gradient_matches(case):
    """Every parameter, among them the stem conv, the attentions, Eq. 12's kernel and the head."""
    _, _, _, grads = case["ours"]
    _, _, _, t_params = case["twin"]
    assert set(grads) == set(t_params)
    for name in (
        "backbone.stem_conv.weight",
        "channel_att0.w1.weight",
        "spatial_att0.conv.weight",
        "rotation1.weight",
        "head2.pred.weight",
    ):
        assert float(torch.linalg.vector_norm(t_params[name].grad)) > 0, name
    errors = {name: scaled_error(grads[name], p.grad) for name, p in t_params.items()}
    worst = max(errors, key=errors.get)
    assert errors[worst] < GRAD_TOL, (worst, errors[worst])


def test_a_transposed_kernel_is_caught(case):
    """The converter's HWIO -> OIHW with H and W swapped on the stem (6x6, not symmetric)."""
    raw, _, _, _ = case["ours"]
    config = case["config"]
    state = convert.to_state_dict(case["params"])
    stem = "backbone.stem_conv.weight"
    state[stem] = state[stem].transpose(2, 3).contiguous()  # OIWH instead of OIHW
    twin = GraspDetectorTwin(config.model, config.data.num_classes, 6)
    twin.load_state_dict(state)
    with torch.no_grad():
        t_raw, _ = twin(step.to_torch(case["batch"])["image"])
    assert scaled_error(raw, t_raw) > 100 * FORWARD_TOL


def test_the_other_mirrored_options_match():
    """Per-location ω (Eq. 12 "spatial"), strided-conv fusion, Eq. 11 without its residual."""
    config = tiny_config(
        rotation_weights="spatial", fusion_downsample="strided_conv", context_residual=False
    )
    batch = bench_train.synthetic_batch(config, np.random.default_rng(1))
    model = detector.build_model(config.model, config.data.num_classes)
    params = break_symmetry(
        jax.jit(model.init)(jax.random.key(2), jnp.zeros((1, SIZE, SIZE, 6)))["params"], 1
    )
    assert "omega" in params["rotation0"] and "psi1_0" in params["fusion"]
    raw, aux = jax.jit(model.apply)({"params": params}, batch["image"])
    with torch.no_grad():
        t_raw, t_aux = twin_of(config, params)(step.to_torch(batch)["image"])
    assert scaled_error(raw, t_raw) < FORWARD_TOL
    assert scaled_error(aux["attention_logits"], t_aux["attention_logits"]) < FORWARD_TOL


@pytest.mark.slow
def test_train_steps_match_ours():
    """Three steps of our TrainProgram step vs the twin's trainer (clip, AdamW, schedule, EMA).

    Adam's update is ``lr · m̂ / sqrt(v̂)``, about ``±lr`` whatever the gradient's size, so an
    element whose gradient is near 0 can differ by a fair part of ``lr`` while the gradients agree
    to float32: bounded are the mean and the 99.9th percentile of the update error, in units of
    ``lr``. The weight decay is large enough to show in the update (a wrong mask would), the clip
    is active (gradient norm ~30 > 1).
    """
    config = tiny_config()
    config.optim.warmup_steps = 1  # step 0 has lr 0; steps 1, 2 the peak lr
    config.optim.weight_decay = 1.0
    config.optim.grad_clip_norm = 1.0
    lr = config.optim.lr
    batch = bench_train.synthetic_batch(config, np.random.default_rng(0))
    program = TrainProgram.create(config)
    init_key, train_key = program.keys(0)
    host = program.init_state(init_key, None)
    params0 = program.layout.unravel(host.params)
    state, device_batch = program.parallel.put_state(host), program.parallel.put_batch(batch)
    train_step = program.train_step()
    trainer = step.make_trainer(config, params0, num_train_steps(config), compile=False)
    inputs = step.to_torch(batch)
    for _ in range(3):
        state, metrics = train_step(state, device_batch, train_key)
        _, t_norm = trainer.step(inputs["image"], inputs["targets"])
        norm = float(program.parallel.unreplicate(metrics)["grad_norm"])
        assert norm > config.optim.grad_clip_norm
        # Later norms are of parameters already a few float32-noisy updates apart.
        np.testing.assert_allclose(float(t_norm), norm, rtol=1e-3)
    final = program.parallel.get_state(state)
    start = convert.to_state_dict(params0)
    ours = convert.to_state_dict(program.layout.unravel(final.params))
    ours_ema = convert.to_state_dict(program.layout.unravel(final.ema_params))
    names = [name for name, _ in trainer.model.named_parameters()]

    def error(ours_tree, twin_tensors):
        return np.concatenate(
            [
                np.abs(ours_tree[n].numpy() - t.detach().numpy()).ravel()
                for n, t in zip(names, twin_tensors, strict=True)
            ]
        )

    moved = np.concatenate([np.abs(ours[n].numpy() - start[n].numpy()).ravel() for n in names])
    assert np.mean(moved) > 0.5 * lr  # the steps did move the parameters
    update_error = error(ours, trainer.params)
    assert np.mean(update_error) < 1e-3 * lr
    assert np.quantile(update_error, 0.999) < 1e-2 * lr
    ema_error = error(ours_ema, trainer.ema)
    assert np.mean(ema_error) < 1e-3 * lr


def test_options_the_twin_does_not_mirror_raise():
    config = tiny_config(compute_dtype="bfloat16")
    with pytest.raises(NotImplementedError, match="model.compute_dtype"):
        GraspDetectorTwin(config.model, config.data.num_classes, 6)
    config = tiny_config(conv_precision="bfloat16")
    with pytest.raises(NotImplementedError, match="model.conv_precision"):
        GraspDetectorTwin(config.model, config.data.num_classes, 6)
    config.loss.box_iou = "probiou"
    with pytest.raises(NotImplementedError, match="loss.box_iou"):
        TotalLossTwin(config.loss, SIZE)


@pytest.mark.parametrize("field", ["compute_dtype", "conv_precision"])
def test_bfloat16_settings_run_the_twin_under_autocast(field):
    """Ours in bfloat16 (either setting): the twin is built float32 and trains under autocast."""
    config = tiny_config(**{field: "bfloat16"})
    program = TrainProgram.create(tiny_config())
    params = program.layout.unravel(program.init_state(program.keys(0)[0], None).params)
    trainer = step.make_trainer(config, params, num_train_steps(config), compile=False)
    assert trainer.autocast == torch.bfloat16
    assert config.model[field] == "bfloat16"  # the caller's config is left as it was
    float32 = step.make_trainer(tiny_config(), params, num_train_steps(config), compile=False)
    assert float32.autocast is None
