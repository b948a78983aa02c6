"""The package layout's import direction (README § Layout), as ``make lint`` checks it.

``lint-imports`` reads the contracts in pyproject.toml: the layers from
``jgrasp.core`` up to ``jgrasp.app``/``jgrasp.bench``, train and eval independent,
and no library import of ``experiments``.
"""

from __future__ import annotations

import os
import pathlib
import shutil
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
LINT_IMPORTS = shutil.which("lint-imports", path=os.path.dirname(sys.executable))


def _lint_imports(cwd: pathlib.Path, config: pathlib.Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(cwd)}
    return subprocess.run(
        [LINT_IMPORTS, "--config", str(config), "--no-cache"],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


@pytest.fixture(scope="module")
def lint_imports():
    if LINT_IMPORTS is None:
        pytest.fail(
            "lint-imports is not installed: it is a dev dependency (pip install -e '.[dev]')"
        )
    return _lint_imports


def test_the_repository_keeps_its_import_contracts(lint_imports):
    result = lint_imports(ROOT, ROOT / "pyproject.toml")
    assert result.returncode == 0, result.stdout + result.stderr
    assert "0 broken" in result.stdout


@pytest.mark.parametrize(
    "module, imports",
    [
        ("jgrasp/eval/decode.py", "from jgrasp.train import loop"),  # eval and train are siblings
        (
            "data_pipeline/pipeline.py",
            "def f():\n    from jgrasp.model import detector",
        ),  # upward, lazily
        (
            "jgrasp/train/loop.py",
            "import experiments.tiny",
        ),  # the library never imports experiments
    ],
)
def test_an_import_against_the_direction_is_reported(lint_imports, tmp_path, module, imports):
    """A copy of the package skeleton with one offending import breaks a contract."""
    for package in ("jgrasp", "data_pipeline", "experiments"):
        for init in (ROOT / package).rglob("__init__.py"):
            target = tmp_path / init.relative_to(ROOT)
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_text("")
    for name in ("jgrasp/train/loop.py", "jgrasp/model/detector.py", "experiments/tiny.py", module):
        (tmp_path / name).touch()
    (tmp_path / module).write_text(imports + "\n")
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    result = lint_imports(tmp_path, tmp_path / "pyproject.toml")
    assert result.returncode != 0, result.stdout
    assert "BROKEN" in result.stdout and module.replace("/", ".")[:-3] in result.stdout
