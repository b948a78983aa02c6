"""Sweep files: ``get_sweep()`` returns a base experiment and one override dict per run."""

# The quickstart's schedule when README § Results recorded the sweeps made before
# ``make sweep SWEEP=quickstart_budget`` (1750 steps since): they keep it, so each still trains
# what its table measured.
QUICKSTART_1000_STEPS = {"train.steps": 1000}
