"""The online layer of section 2.4 (Eq. 14-17), one block per module, each pure.

Flow of one frame: :mod:`~jgrasp.system.schedule` (Eq. 14) picks a queued
frame -> the predictor (not imported here: its per-detection dicts come in
through :mod:`~jgrasp.system.detections`) -> :mod:`~jgrasp.system.buffer`
(Eq. 15) tracks targets over frames -> :mod:`~jgrasp.system.check` releases
the consistent ones -> :mod:`~jgrasp.system.packet` (Eq. 16) maps them into
base-frame task packets -> the executor's results go through
:mod:`~jgrasp.system.feedback` back into the thresholds and priorities ->
:mod:`~jgrasp.system.cost` (Eq. 17) scores a run. Defaults:
:mod:`~jgrasp.system.config`.

Around the blocks (not pure: clocks, files, sockets, simulation):
:mod:`~jgrasp.system.runner` runs them tick by tick on a frame source
(:mod:`~jgrasp.system.frames`; :mod:`~jgrasp.system.sources`: a folder, the
closed-loop synthetic cell; :mod:`~jgrasp.system.bag`: ROS bags) and hands the
packets to executors (the cell, :mod:`~jgrasp.system.transport`: ZeroMQ);
:mod:`~jgrasp.system.oracle` gives the cell's labels as detections;
:mod:`~jgrasp.system.stream` and :mod:`~jgrasp.system.report` are the
``jgrasp stream`` and ``jgrasp system-report`` commands.
"""
