"""Defaults of the online layer (section 2.4), to become ``config.system`` of an experiment.

One sub-dict per block; every block reads only its own (Eq. 16 needs none: the
camera comes with the frame, class names with the predictor). Units are in the field
comments: seconds, metres, pixels of the original image, radians.
The paper's Eq. 14 weights are called ``w_*`` here, because α, β and γ already
name the Eq. 8, 10 and 11 weights of the network.
"""

from __future__ import annotations

import ml_collections


def get_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()

    # Eq. 14: the bounded frame queue and the pick rule.
    s = c.schedule = ml_collections.ConfigDict()
    s.queue_size = 4  # frames held at most; a push into a full queue drops the oldest
    s.max_age_s = 0.25  # a frame older than this at a tick is stale: dropped, counted
    s.w_confidence = 0.4  # weight of the frame's expected confidence s_k (paper: α)
    s.w_freshness = 0.4  # weight of exp(-μ (τ_t - τ_k)) (paper: β)
    s.w_priority = 0.2  # weight of the queue priority q_k (paper: γ)
    s.freshness_decay_per_s = 10.0  # μ, 1/s: the freshness term halves every ln2/μ s
    s.prior_confidence = 0.5  # s_k of a source no inference has reported on yet

    # Eq. 15: tracks of grasp targets.
    b = c.buffer = ml_collections.ConfigDict()
    b.retention = 0.6  # λ, history retention per frame in [0, 1)
    b.retention_threshold = 0.3  # ξ: detections scoring ≤ ξ are dropped before association
    b.birth_hits = 3  # matched frames before a track is confirmed
    b.death_misses = 3  # consecutive missed frames that end a confirmed track
    b.max_centre_frac = 0.5  # gate: centre distance ≤ this × the track's max(w, h)
    b.min_iou = 0.05  # gate: rotated IoU of detection and track ≥ this
    b.centre_cost = 1.0  # cost per (centre distance / track size), next to (1 - IoU)
    b.class_mismatch_cost = 0.5  # added cost when a detection's class differs from the track's vote

    # Consistency check before release.
    k = c.check = ml_collections.ConfigDict()
    k.min_hits = 3  # frames the track must have been matched in
    k.min_score = 0.4  # the track's presence score must reach this (feedback moves it)
    k.depth_patch = 2  # px: depth is read within this radius of the centre pixel
    k.workspace_min = (-0.35, -0.35, -0.01)  # base frame, m: the reachable box (x, y, z)
    k.workspace_max = (0.35, 0.35, 0.30)
    k.stroke_min_m = 0.002  # the gripper's smallest useful opening, m
    k.stroke_max_m = 0.085  # its full stroke, m
    k.finger_clearance_m = 0.004  # added to the opening on each side before the stroke test
    k.max_centre_dev_frac = 0.25  # |detection - track| centre ≤ this × the track's w
    k.max_angle_dev_rad = 0.35  # |detection - track| angle (π-periodic) ≤ this

    # Executor feedback: how much each result moves the live thresholds.
    f = c.feedback = ml_collections.ConfigDict()
    # (score threshold, retention threshold ξ, priority boost of the target's source), per result
    f.success = (-0.01, -0.01, -0.1)
    f.slip = (0.02, 0.0, 0.1)
    f.miss = (0.03, 0.02, 0.2)
    f.collision = (0.05, 0.03, 0.2)
    f.score_range = (0.2, 0.9)  # bounds of the live score threshold
    f.retention_range = (0.1, 0.8)  # bounds of the live ξ
    f.priority_boost_max = 0.5  # bound of a source's boost (q_k is clipped to [0, 1])

    # Eq. 17: the system cost.
    j = c.cost = ml_collections.ConfigDict()
    j.weights = (0.25, 0.25, 0.25, 0.25)  # ω1..ω4; divided by their sum
    j.latency_ref_s = 0.05  # t̄_inf giving a latency term of 0.5
    j.jitter_ref_s = 0.005  # σ_fb giving a jitter term of 0.5

    # The stream runner (jgrasp.system.runner); `jgrasp stream` flags override these.
    r = c.stream = ml_collections.ConfigDict()
    r.rate_hz = 0.0  # camera rate; 0 = as fast as possible (one frame per tick)
    r.max_frames = 200  # frames read before the run ends (0 = until the source ends)
    r.drain_s = 2.0  # after the last frame, how long to wait for feedback on packets in flight
    r.zmq_pub = (
        ""  # e.g. "tcp://127.0.0.1:5556": publish packets there (JSON frames); "" = no transport
    )
    r.zmq_feedback = ""  # e.g. "tcp://127.0.0.1:5557": PULL socket for executor feedback
    # Best-first cap on one frame's packets; 0 = none, except with the synthetic cell, where 0 means
    # cell.executions_per_frame (it takes no more per frame).
    r.max_packets_per_frame = 0
    r.use_buffer = True  # False: Eq. 15 memoryless (Table 7's ablation; jgrasp.system.runner)
    r.use_check = True  # False: release every matched track with a depth reading at its centre
    r.use_feedback = True  # False: executor results are logged but move no threshold

    # The closed-loop synthetic cell (jgrasp.system.sources.SyntheticCell).
    e = c.cell = ml_collections.ConfigDict()
    e.scenario = (
        ""  # one of vocabulary.SCENARIOS, or "" = the generator's scenario of each scene index
    )
    e.first_scene = (
        -1
    )  # generator scene index the cell starts from; -1 = the first after the dataset
    e.max_scenes = 0  # scenes before the source ends (0 = no limit)
    e.max_attempts_per_scene = 12  # executions before the cell moves on to the next scene
    e.max_idle_frames = 20  # frames without an execution before the cell moves on to the next scene
    e.executions_per_frame = (
        1  # packets of one frame executed (best score first); the rest "skipped"
    )
    e.camera_jitter_m = 0.001  # σ of the camera eye/target jitter per frame, m
    e.settle_s = 0.3  # simulated seconds the scene settles after each execution
    e.truth = False  # attach the generator's labels of each render to the frame (oracle stand-ins)

    # make system-report (jgrasp.system.report): sizes of its runs.
    p = c.report = ml_collections.ConfigDict()
    p.first_scene = -1  # cell scene index every run starts from (-1: as cell.first_scene)
    p.latency_frames = 40  # Table 5: frames per backend
    p.cycles = 40  # Table 6: frames per scenario
    p.ablation_frames = 60  # Table 7: frames per variant
    p.replay_frames = 8  # overload: distinct cell frames replayed
    p.overload_frames = 10000  # overload: frames arriving at twice the inference rate
    p.invalid_every = 5  # overload: every n-th frame's depth is dropped out (NaN)
    return c
