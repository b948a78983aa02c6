import math

import pytest

from jgrasp.bench import profile
from jgrasp.bench import train as bench_train
from jgrasp.train.loop import TrainProgram


def test_attribute_shares_overlaps_and_gives_containers_only_the_rest():
    ops = [
        profile.Op("a", 0.0, 10.0, "t0"),
        profile.Op("b", 5.0, 15.0, "t1"),
        profile.Op("loop", 0.0, 20.0, "t0"),  # a while thunk around both
    ]
    ns = profile.attribute(ops, ["conv_fwd", "groupnorm", "other"], [False, False, True])
    # 0-5: a alone; 5-10: a and b share; 10-15: b alone; 15-20: only the loop runs.
    assert ns == pytest.approx({"conv_fwd": 7.5, "groupnorm": 7.5, "other": 5.0})


def test_copies_and_loop_fusions_end_with_their_own_event():
    hlo = """HloModule m

ENTRY %main (p: f32[4]) -> f32[4] {
  %p = f32[4]{0} parameter(0)
  %copy.1 = f32[4]{0} copy(%p)
  %add_fusion = f32[4]{0} fusion(%copy.1), kind=kLoop, calls=%fused_add
  %ynn_fusion = f32[4]{0} fusion(%add_fusion), kind=kCustom, calls=%fused_ynn
  ROOT %convolution.2 = f32[4]{0} convolution(%ynn_fusion, %p), dim_labels=b0f_0io->b0f
}
"""
    instructions, _ = profile.parse_hlo(hlo)
    assert instructions["add_fusion"].kind == "kLoop"
    synchronous = profile.synchronous_ops(instructions)
    assert synchronous == {"copy.1", "add_fusion"}
    # A copy's late "end:" is the executor's bookkeeping; a convolution's is its completion.
    assert profile.end_ns("copy.1", 10.0, 60.0, synchronous) == 10.0
    assert profile.end_ns("convolution.2", 10.0, 60.0, synchronous) == 60.0
    assert profile.end_ns("convolution.2", 10.0, None, synchronous) == 10.0


@pytest.fixture(scope="module")
def tiny_profile():
    config = bench_train.seeds_config(2)  # n at 1/16 widths, 64 px, batch 2
    layout = TrainProgram.create(config).layout
    conv_kernels = sum(len(s) == 4 for s in layout.shapes)  # HWIO; dense kernels are 2-D
    return profile.profile_step(config, steps=2), conv_kernels


@pytest.mark.slow
def test_profile_of_a_tiny_step_maps_every_event(tiny_profile):
    r, conv_kernels = tiny_profile
    assert set(r["categories_ms"]) == set(profile.CATEGORIES)
    assert r["unmapped_ops"] == [] and r["categories_ms"]["unmapped"] == 0.0
    assert r["unresolved_backward_convs"] == []
    assert math.isclose(sum(r["shares_pct"].values()), 100.0, abs_tol=1e-6)
    assert sum(r["categories_ms"].values()) == pytest.approx(r["traced_step_ms"], rel=1e-6)
    for category in profile.CONV_CATEGORIES + ("groupnorm", "attention", "optimizer"):
        assert r["categories_ms"][category] > 0.0, category
    # Each convolution runs forward and has a weight gradient; all but the stem's (its input
    # is the image) an input gradient. XLA drops the metadata of most weight gradients, so
    # this checks that the kernel-dims rule finds every one of them.
    thunks = r["thunks_per_step"]
    assert thunks["conv_fwd"] == thunks["conv_bwd_weights"] == conv_kernels
    assert thunks["conv_bwd_data"] == conv_kernels - 1
    assert r["flops_per_step"] > 0.0
