"""Task-aligned assignment on a hand-built 64 px grid.

Candidates, top-k per gt, conflicts, padding.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jgrasp.core import grid
from jgrasp.train import assign

SIZE = 64  # levels: 8x8 (stride 8), 4x4 (16), 2x2 (32); P = 84
TABLE = grid.location_table(SIZE)
CELL_XY = jnp.asarray(np.stack([TABLE["gx"], TABLE["gy"]], -1))
STRIDE = jnp.asarray(TABLE["stride"])
P = len(TABLE["gx"])
_START = {8: 0, 16: 64, 32: 80}
_WIDTH = {8: 8, 16: 4, 32: 2}


def loc(stride, gx, gy):
    return _START[stride] + gy * _WIDTH[stride] + gx


def _cands(box):
    c = assign.candidates(CELL_XY, STRIDE, jnp.asarray([box], jnp.float32))
    return set(np.flatnonzero(np.asarray(c[:, 0])).tolist())


def test_candidates_inside_the_rectangle_and_reachable_by_the_offset():
    # Centre (21, 22): on stride 8 offsets 2.625/2.75 reach cells x, y in {2, 3}; all four centres
    # (20 or 28 px) are inside the 30 px square. Stride 16: x, y in {0, 1} (centres 8, 24 px).
    # Stride 32: only cell (0, 0) (the centre 48 px of cell 1 is outside).
    square = [21.0, 22.0, 30.0, 30.0, 0.0]
    expected = {loc(8, x, y) for x in (2, 3) for y in (2, 3)} | {
        loc(16, x, y) for x in (0, 1) for y in (0, 1)
    }
    assert _cands(square) == expected | {loc(32, 0, 0)}
    # A 1 px thin rectangle covers no cell centre: only the cell holding its centre, on each level.
    assert _cands([44.3, 44.6, 40.0, 1.0, 0.0]) == {loc(8, 5, 5), loc(16, 2, 2), loc(32, 1, 1)}
    # Rotation: a 40 x 6 bar along the down-right diagonal covers cells (2, 2) and (3, 3) of
    # stride 8; turned to the up-right diagonal only (2, 2), which holds its centre.
    level8 = set(range(64))
    assert _cands([20.5, 20.5, 40.0, 6.0, np.pi / 4]) & level8 == {loc(8, 2, 2), loc(8, 3, 3)}
    assert _cands([20.5, 20.5, 40.0, 6.0, -np.pi / 4]) & level8 == {loc(8, 2, 2)}


def _run(scores, pred_box, gt_box, gt_cls, gt_valid, topk, alpha, beta):
    f = jax.jit(lambda *a: assign.task_aligned(*a, topk=topk, alpha=alpha, beta=beta))
    out = f(
        jnp.asarray(scores, jnp.float32),
        jnp.asarray(pred_box, jnp.float32),
        CELL_XY,
        STRIDE,
        jnp.asarray(gt_box, jnp.float32),
        jnp.asarray(gt_cls, jnp.int32),
        jnp.asarray(gt_valid),
    )
    return [np.asarray(x) for x in out]


A = [21.0, 22.0, 30.0, 30.0, 0.0]  # class 0
E = [22.0, 21.0, 30.0, 30.0, 0.0]  # class 1, shares A's candidates


def test_topk_by_score_and_conflicts_go_to_the_larger_metric():
    scores = np.full((P, 2), 0.05, np.float32)
    scores[:, 0] = 0.1
    scores[loc(8, 2, 2), 0] = 0.9
    scores[loc(8, 3, 3), 0] = 0.8
    scores[loc(8, 3, 3), 1] = 0.95
    scores[loc(16, 1, 1), 1] = 0.7
    scores[loc(8, 7, 7), :] = 1.0  # high score but a candidate of neither: never positive
    pred = np.tile(np.asarray(A, np.float32), (P, 1))
    gt = [A, E, A]
    positive, index, metric = _run(
        scores, pred, gt, [0, 1, 0], [True, True, False], topk=2, alpha=1.0, beta=0.0
    )
    # A's top 2: (2,2) 0.9 and (3,3) 0.8; E's: (3,3) 0.95 and stride-16 (1,1) 0.7; (3,3) goes to E.
    assert set(np.flatnonzero(positive).tolist()) == {loc(8, 2, 2), loc(8, 3, 3), loc(16, 1, 1)}
    assert index[loc(8, 2, 2)] == 0 and index[loc(8, 3, 3)] == 1 and index[loc(16, 1, 1)] == 1
    np.testing.assert_allclose(
        metric[[loc(8, 2, 2), loc(8, 3, 3), loc(16, 1, 1)]], [0.9, 0.95, 0.7], rtol=1e-6
    )
    assert not np.any(index == 2)  # the padded gt takes nothing
    assert metric[~positive].max() == 0.0


def test_iou_decides_between_equal_scores_and_small_gt_takes_what_it_has():
    scores = np.full((P, 1), 0.5, np.float32)
    far = [200.0, 200.0, 5.0, 5.0, 0.0]
    pred = np.tile(np.asarray(far, np.float32), (P, 1))
    pred[loc(16, 0, 1)] = [23.0, 22.0, 28.0, 30.0, 0.1]  # close to A
    positive, index, metric = _run(scores, pred, [A], [0], [True], topk=1, alpha=0.0, beta=1.0)
    assert np.flatnonzero(positive).tolist() == [loc(16, 0, 1)]
    assert 0.5 < metric[loc(16, 0, 1)] < 1.0  # = its ProbIoU with A
    thin = [44.3, 44.6, 40.0, 1.0, 0.0]
    positive, _, _ = _run(scores, pred, [thin], [0], [True], topk=5, alpha=1.0, beta=0.0)
    assert set(np.flatnonzero(positive).tolist()) == {loc(8, 5, 5), loc(16, 2, 2), loc(32, 1, 1)}
