import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from data_pipeline import config as data_config
from jgrasp.bench import conv_layers
from jgrasp.bench import train as bench_train
from jgrasp.model import detector
from jgrasp.ops import conv as conv_lib
from jgrasp.ops import kernels as kernels_lib
from jgrasp.ops.native import library
from jgrasp.train.loop import TrainProgram

native = pytest.mark.skipif(
    library.unavailable_reason() is not None, reason="the native library is not built here"
)


@pytest.fixture(scope="module")
def tiny():
    config = bench_train.seeds_config(1)  # n at 1/16 widths, 64 px, batch 2
    return config, conv_layers.network_convs(config)


def _forward_hlo(config) -> str:
    model = detector.build_model(config.model, config.data.num_classes, kernels_lib.Kernels())
    s, _, c = data_config.image_shape(config.data)
    images = jnp.zeros((int(config.data.batch_size), s, s, c))
    params = jax.eval_shape(model.init, jax.random.key(0), images)["params"]
    return jax.jit(lambda p, x: model.apply({"params": p}, x)).lower(params, images).as_text()


def test_every_convolution_of_the_forward_is_listed_once_per_call(tiny):
    config, counts = tiny
    assert sum(counts.values()) == _forward_hlo(config).count("stablehlo.convolution")
    # every HWIO kernel of the model is some listed convolution's
    kernels = {tuple(s) for s in TrainProgram.create(config).layout.shapes if len(s) == 4}
    assert kernels <= {layer.rhs for layer in counts}


def test_only_the_stem_convolves_the_network_input(tiny):
    config, counts = tiny
    s, _, c = data_config.image_shape(config.data)
    on_input = [layer for layer in counts if layer.on_input]
    assert len(on_input) == 1
    (stem,) = on_input
    assert stem.lhs == (int(config.data.batch_size), s, s, c) and counts[stem] == 1
    assert stem.strides == (2, 2)


def _layer(lhs=(2, 12, 12, 8), rhs=(3, 3, 8, 16), groups=1):
    """A 3x3 stride-2 convolution, padding 1."""
    return conv_layers.ConvLayer(
        lhs=lhs,
        rhs=rhs,
        strides=(2, 2),
        padding=((1, 1), (1, 1)),
        dilation=(1, 1),
        groups=groups,
        on_input=False,
    )


def test_flops_count_the_output_times_the_kernel_window():
    layer = _layer(lhs=(2, 8, 8, 6), rhs=(3, 3, 3, 4), groups=2)
    assert layer.out_shape() == (2, 4, 4, 4)
    assert layer.flops() == 2 * (2 * 4 * 4 * 4) * (3 * 3 * 3)


def test_each_direction_is_the_convolutions_own_gradient():
    layer = _layer()
    k = jax.random.split(jax.random.key(0), 3)
    x, w = jax.random.normal(k[0], layer.lhs), jax.random.normal(k[1], layer.rhs)
    ct = jax.random.normal(k[2], layer.out_shape())
    fns = conv_layers.direction_fns(layer, lax.conv_general_dilated)
    y, vjp = jax.vjp(lambda x, w: layer.apply(lax.conv_general_dilated, x, w), x, w)
    dx, dw = vjp(ct)
    for name, want in (("fwd", y), ("bwd_data", dx), ("bwd_weights", dw)):
        got = fns[name](x, w, ct)
        assert got.shape == want.shape, name
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5, err_msg=name)


@native
@pytest.mark.parametrize("precision", conv_lib.CONV_PRECISIONS)
def test_each_direction_runs_its_own_onednn_call_alone(precision):
    """The timed program holds the one oneDNN call it is named after: XLA drops the others'
    unused outputs."""
    layer = _layer()
    x, w = jnp.ones(layer.lhs), jnp.ones(layer.rhs)
    ct = jnp.ones(layer.out_shape())
    fns = conv_layers.direction_fns(layer, conv_lib.conv_general_dilated("onednn", precision))
    for name, fn in fns.items():
        text = fn.lower(x, w, ct).compile().as_text()
        calls = {
            t for t in ("fwd", "bwd_data", "bwd_weights") if f'jgrasp_onednn_conv_{t}"' in text
        }
        assert calls == {name}, (name, calls)


@pytest.mark.slow
def test_main_writes_the_table_and_leaves_the_stems_backward_data_out(tmp_path, capsys):
    out = tmp_path / "conv_layers.json"
    conv_layers.main(["--size", "64", "--batch", "2", "--repeats", "1", "--out", str(out)])
    assert "distinct convolutions" in capsys.readouterr().out
    (name,) = [k for k in json.loads(out.read_text()) if k.startswith("n@64")]
    r = json.loads(out.read_text())[name]
    assert r["rows"] and all(min(row["ms"].values()) > 0 for row in r["rows"])
    stem = [row for row in r["rows"] if row["on_input"]]
    assert len(stem) == 1 and stem[0]["in_step"] == ["fwd", "bwd_weights"]
    want = sum(
        row["calls_per_step"] * row["ms"]["bwd_data"] for row in r["rows"] if not row["on_input"]
    )
    assert r["totals_ms"]["bwd_data"] == pytest.approx(want)
    assert r["total_ms"] == pytest.approx(sum(row["step_ms"] for row in r["rows"]))


_NHWC = ("NHWC", "HWIO", "NHWC")


def _conv(x, w):
    return lax.conv_general_dilated(x, w, (1, 1), ((1, 1), (1, 1)), dimension_numbers=_NHWC)


@jax.custom_vjp
def _custom(x, w):
    return _conv(x, w)


_custom.defvjp(lambda x, w: (_conv(x, w), (x, w)), lambda res, g: res)


def _walked(fn, *args):
    closed = jax.make_jaxpr(fn)(*args)
    return conv_layers.jaxpr_convs(closed, data_args=(len(closed.jaxpr.invars) - 1,))


def test_the_walk_goes_into_calls_and_follows_what_depends_on_parameters():
    w, x = jnp.ones((3, 3, 4, 4)), jnp.ones((1, 8, 8, 4))

    def net(w, x):
        a = jax.jit(_conv)(2.0 * x, w)  # data only in: no backward-data needed
        b = jax.jit(_conv)(a, w)  # the same jitted function again, on a parameter's output
        c = _custom(b, w)
        return jax.checkpoint(_conv)(c, w)

    counts = _walked(net, w, x)
    (on_data,) = [layer for layer in counts if layer.on_input]
    (on_params,) = [layer for layer in counts if not layer.on_input]
    assert counts[on_data] == 1 and counts[on_params] == 3
    assert on_data.lhs == (1, 8, 8, 4) and on_data.rhs == (3, 3, 4, 4)


def test_a_convolution_in_a_loop_is_refused_not_miscounted():
    w, x = jnp.ones((3, 3, 4, 4)), jnp.ones((1, 8, 8, 4))

    def looped(w, x):
        return lax.fori_loop(0, 3, lambda i, a: _conv(a, w), x)

    with pytest.raises(NotImplementedError, match="loops and branches"):
        _walked(looped, w, x)
