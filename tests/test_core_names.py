"""jgrasp.core.names: run names cut to fit a progress bar or a figure."""

from __future__ import annotations

import pytest

from jgrasp.core import names


def test_names_that_fit_are_unchanged():
    assert names.cut_middle("quickstart", 48) == "quickstart"
    assert names.cut_middle("x" * 10, 10) == "x" * 10


def test_long_names_keep_their_start_and_end_around_an_ellipsis():
    assert names.cut_middle("abcdefghijk", 10) == "abcd…ghijk"
    assert names.cut_middle("abcdefghijkl", 11) == "abcde…hijkl"
    name = "render_size/" + ",".join(f"model.m{i}=True" for i in range(20)) + ",seed=0"
    cut = names.cut_middle(name, 48)
    assert len(cut) == 48
    assert cut.startswith("render_size/") and cut.endswith(",seed=0") and cut.count("…") == 1


def test_a_limit_without_room_beside_the_ellipsis_is_refused():
    with pytest.raises(ValueError, match="limit must be >= 2"):
        names.cut_middle("abc", 1)
