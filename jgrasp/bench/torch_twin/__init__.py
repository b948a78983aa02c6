"""A PyTorch twin of the grasp detector and its loss, for an honest speed comparison.

The one place in the repository that imports torch (``pip install -e .[bench]``).
It exists so that ``python -m jgrasp.bench.torch_step`` can time our JAX train
step against the same network, loss and optimiser written the way a PyTorch
user would (NCHW modules, ``channels_last``, ``torch.compile``), on the same
batch and weights:

* ``model.py``: :class:`~jgrasp.bench.torch_twin.model.GraspDetectorTwin`,
  ``images [B, S, S, C_in]`` (NHWC, like ours) -> ``(raw [B, P, C + 9], aux)``;
* ``blocks.py``: its building blocks, one per block of :mod:`jgrasp.model`;
* ``loss.py``: :class:`~jgrasp.bench.torch_twin.loss.TotalLossTwin`, Eq. 9/13 of
  :func:`jgrasp.train.losses.total_loss` for the default ``config.loss``;
* ``convert.py``: our flax parameter tree -> the twin's ``state_dict``.

``tests/test_bench_torch_twin.py`` checks that the twin computes the same head
outputs, attention maps, loss and gradients as ours from the same weights.
Options the twin does not mirror raise ``NotImplementedError`` naming the field.
"""
