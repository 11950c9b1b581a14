"""The scan commands' progress bar: :class:`lasercal.progress.Progress`, one bar for every command (kept here so
``from .progress import Progress`` in the commands reads as before). Pure Python: the parsers may import it."""

from __future__ import annotations

from ..progress import BAR_WIDTH, Progress

__all__ = ["BAR_WIDTH", "Progress"]
