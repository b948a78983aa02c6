"""Run names cut to fit where they are shown (progress bars, figures)."""

from __future__ import annotations


def cut_middle(name: str, limit: int) -> str:
    """``name`` cut in the middle to ``limit`` characters, an ellipsis where the cut is.

    A sweep's run names are their override lists (hundreds of characters). The start (the
    sweep) and the end (the seed) are kept; a name that fits is returned unchanged.

    Raises:
      ValueError: ``limit`` < 2 (no room for a character beside the ellipsis).
    """
    if limit < 2:
        raise ValueError(f"limit must be >= 2, got {limit}")
    if len(name) <= limit:
        return name
    head = (limit - 1) // 2
    return name[:head] + "…" + name[len(name) - (limit - 1 - head) :]
