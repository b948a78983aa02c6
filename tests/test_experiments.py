"""Every experiment and sweep file loads, documents its command, and has the documented values."""

from __future__ import annotations

import importlib
import os

import pytest

from jgrasp.app import sweep

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EXPERIMENTS = sorted(f[:-3] for f in os.listdir(os.path.join(ROOT, "experiments"))
                     if f.endswith(".py") and f not in ("base.py", "__init__.py"))
SWEEPS = sorted(f[:-3] for f in os.listdir(os.path.join(ROOT, "experiments", "sweeps"))
                if f.endswith(".py") and f != "__init__.py")


def test_the_required_experiments_exist():
    assert {"tiny", "quickstart", "paper"} <= set(EXPERIMENTS)
    assert {"seeds20", "ablations"} <= set(SWEEPS)


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_experiment_loads_and_documents_its_command(name):
    module = importlib.import_module(f"experiments.{name}")
    assert f"make train EXP={name}" in module.__doc__
    c = module.get_config()
    assert c.name == name and c.workdir == f"runs/{name}"
    assert c.data.image_size % 32 == 0
    assert c.train.devices in ("pmap", "shard_map")
    assert c.train.steps > 0 or c.train.epochs > 0


@pytest.mark.parametrize("name", SWEEPS)
def test_sweep_documents_its_command(name):
    module = importlib.import_module(f"experiments.sweeps.{name}")
    assert f"make sweep SWEEP={name}" in module.__doc__
    _, _, runs = sweep.load_sweep(name)
    assert runs


def test_paper_is_section_3_1():
    c = importlib.import_module("experiments.paper").get_config()
    assert (c.data.image_size, c.data.batch_size, c.optim.lr, c.train.epochs) == (640, 32, 1e-3, 240)
    assert c.model.variant == "s" and c.scenes.preset == "paper" and c.scenes.num_scenes == 18240


def test_quickstart_and_tiny_sizes():
    q = importlib.import_module("experiments.quickstart").get_config()
    assert (q.data.image_size, q.model.variant, q.scenes.preset) == (320, "n", "quickstart")
    t = importlib.import_module("experiments.tiny").get_config()
    assert t.scenes.preset == "tiny" and t.scenes.num_scenes <= 8 and t.data.image_size <= 128
    assert t.train.steps <= 10
