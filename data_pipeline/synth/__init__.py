"""Synthetic industrial grasping scenes (PyBullet, DIRECT mode, TinyRenderer on the CPU).

Stages, one module each (imports run downward):

* :mod:`~data_pipeline.synth.config`: ``config.scenes`` defaults and the tiny/quickstart/paper
  presets;
* :mod:`~data_pipeline.synth.parts`: part classes (shaft, plate, bracket, block, irregular) as JSON
  specs and PyBullet bodies;
* :mod:`~data_pipeline.synth.scenes`: the four scenarios, spawning without overlap, settling,
  rebuilding a settled scene from its spec;
* :mod:`~data_pipeline.synth.camera`: K, T_base_cam, projection, and the one mapping between 3-D
  gripper poses and pixel grasp rectangles;
* :mod:`~data_pipeline.synth.render`: RGB (+ metal highlights), metric depth with sensor noise and
  holes, visible and amodal masks;
* :mod:`~data_pipeline.synth.gripper`: the simulated parallel-jaw gripper and ``execute_grasp``;
* :mod:`~data_pipeline.synth.labels`: geometric grasp candidates, their score, simulated checking;
* :mod:`~data_pipeline.synth.generate`: scene -> sample dict, shards in parallel, resumable,
  manifest;
* :mod:`~data_pipeline.synth.montage`: a PNG to look at;
* :mod:`~data_pipeline.synth.rectangles`: painted rectangles with exact grasps, in memory and
  without PyBullet (benchmark input, test fixture).

Speed: ``python -m jgrasp.bench.synth``.
"""
