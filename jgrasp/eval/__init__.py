"""Evaluation: decode the head, rotated NMS, the paper's metrics and a report.

``make eval EXP=<name> [CKPT=<run dir | ckpt dir | ckpt/<step>>]
[ARGS="--compare=<other ckpt> --out=<dir>"]`` runs :func:`jgrasp.eval.run.evaluate_for_config`;
modules, in the order data flows:

* :mod:`~jgrasp.eval.decode`: raw ``[B, P, C+9]`` -> top-k candidates (jitted; the letterbox
  is undone by ``data_pipeline.augment.unletterbox_grasps``);
* :mod:`~jgrasp.eval.nms`: greedy rotated NMS (shapely);
* :mod:`~jgrasp.eval.metrics`: mAP (VOC all-point), rectangle metric, Table 2-4 quantities;
* :mod:`~jgrasp.eval.sim_success`: predicted grasps executed by the simulated gripper;
* :mod:`~jgrasp.eval.report`: report.md, metrics.json, PNGs;
* :mod:`~jgrasp.eval.config`: ``config.eval`` defaults.
"""
