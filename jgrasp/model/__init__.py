"""The grasp detector (paper sections 2.2-2.3), one file per block.

=================  ==========================================================
module             contents
=================  ==========================================================
config.py          ``model_default()``, ``loss_default()``: every switch/weight
layers.py          Conv+GroupNorm+SiLU, channel rounding, repeat-upsampling
norm.py            GroupNorm (+ SiLU) with a hand-written gradient
backbone.py        CSP (YOLOv5 v6) backbone, outputs at strides 8/16/32
scale_coding.py    Eq. 5 scale coding
attention.py       Eq. 6 channel attention, Eq. 7 spatial attention
fusion.py          Eq. 8 bidirectional softmax-weighted fusion
enhance.py         Eq. 10 gradient-enhanced features
context.py         Eq. 11 local softmax context compensation
rotation.py        Eq. 12 rotation-kernel aggregation (folded and K-conv forms)
head.py            anchor-free head in the :mod:`jgrasp.core.grid` channel layout
detector.py        ``build_model(model_cfg, num_classes)``: the whole network
                   (convolutions through :mod:`jgrasp.ops.conv`)
info.py            ``print_model_info(config)``: parameters and FLOPs
=================  ==========================================================

The loss (Eq. 9, Eq. 13) is :mod:`jgrasp.train.losses`.
"""
