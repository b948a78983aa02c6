"""jgrasp.runtime.run_log: library INFO goes to the run's log file, the console keeps warnings."""

from __future__ import annotations

import logging

import pytest
from absl import logging as absl_logging

from jgrasp.runtime import run_log


@pytest.fixture
def restore_logging():
    console = absl_logging.get_absl_handler()
    root = logging.getLogger()
    level, handlers, root_level, filters = (
        console.level,
        list(root.handlers),
        root.level,
        list(console.filters),
    )
    root.setLevel(logging.INFO)
    yield console
    for h in root.handlers:
        if h not in handlers:
            root.removeHandler(h)
            h.close()
    console.setLevel(level)
    console.filters = filters
    root.setLevel(root_level)


def test_info_goes_to_the_file_and_warnings_to_both(tmp_path, restore_logging):
    path = run_log.route(str(tmp_path / "run"), verbose=False)
    assert path == str(tmp_path / "run" / run_log.LOG_FILE)
    library = logging.getLogger("orbax.checkpoint.some_module")
    library.info("CheckpointManager init: many options")
    library.warning("something the user should see")
    for h in logging.getLogger().handlers:
        h.flush()
    text = open(path).read()
    assert (
        "CheckpointManager init: many options" in text and "something the user should see" in text
    )
    console = restore_logging
    assert console.level == logging.WARNING  # the console handler drops INFO

    def record(message):
        return logging.LogRecord("orbax", logging.WARNING, __file__, 1, message, None, None)

    assert console.filter(record("something the user should see"))
    assert not console.filter(record("Requested `tracked_metric`; did not provide metrics."))
    assert not console.filter(record("Given directory is read only=/runs/x/ckpt"))


def test_verbose_keeps_the_console_as_it_was_and_no_folder_no_file(tmp_path, restore_logging):
    console = restore_logging
    console.setLevel(logging.NOTSET)
    assert run_log.route(None, verbose=True) is None
    assert console.level == logging.NOTSET


def test_the_run_folder_is_made_at_the_first_record_not_before(tmp_path, restore_logging, capsys):
    run = tmp_path / "run"
    run_log.route(str(run), verbose=False)
    assert not run.exists()  # a command that fails its config checks leaves no folder
    logging.getLogger("jax").info("first record")
    assert "first record" in (run / run_log.LOG_FILE).read_text()
    blocked = tmp_path / "file"
    blocked.write_text("not a folder")
    run_log.route(str(blocked / "run"), verbose=False)
    logging.getLogger("jax").info("dropped")  # the command reports the folder itself
    assert "Logging error" not in capsys.readouterr().err
