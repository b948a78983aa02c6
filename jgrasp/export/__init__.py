"""Deployment: jax2onnx export with a parity gate, and one predictor over ONNX Runtime or JAX.

Sits above ``eval/`` in the import order (it uses eval's decoder and NMS, the
model, the checkpoints and the data side's Eq. 1 input); nothing below imports it.

* :mod:`~jgrasp.export.contract`: what an exported model promises (ONNX ``metadata_props``);
* :mod:`~jgrasp.export.trained`: a checkpoint with its model, contract and grasp prior;
* :mod:`~jgrasp.export.onnx_export`: ``jgrasp export`` (jax2onnx + the parity gate of
  :mod:`~jgrasp.export.parity`);
* :mod:`~jgrasp.export.predictor`: ``Predictor.from_onnx`` / ``from_checkpoint``, ``predict``;
* :mod:`~jgrasp.export.inputs`, :mod:`~jgrasp.export.predict`: ``jgrasp predict`` over files
  and folders.
"""
