"""Sweep files: ``get_sweep()`` returns a base experiment and one override dict per run."""

# The quickstart's loss before ``make sweep SWEEP=iou_terms`` made the ProbIoU terms its
# default: the paper's Eq. 13 alone. The sweeps recorded with it keep it, so each still trains
# what its README table measured.
QUICKSTART_EQ13_LOSS = {"loss.box_iou": "none", "loss.obj_target": "binary"}

# The quickstart's recipe when README § Results recorded the sweeps made before
# ``make sweep SWEEP=quickstart_budget`` (1750 steps since): its schedule and its loss.
QUICKSTART_1000_STEPS = {"train.steps": 1000, **QUICKSTART_EQ13_LOSS}
