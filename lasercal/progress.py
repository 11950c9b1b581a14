"""Progress on stderr for long steps: a bar per step, and timestamped messages between them.

- :class:`Progress` is one step's bar, a ``progress(done, total)`` callback: on a terminal it redraws one line
  (``observing images [#####.....]  52 %  3.1 s``) at most ten times a second; elsewhere (a log file, CI) it stays
  silent for the first ``quiet_seconds`` and then writes a plain line every ``line_seconds``, so short steps print
  nothing and long ones show they are alive. :meth:`Progress.close` ends the line (or says how long a long step took).
  The scan commands import it through ``lasercal/commands/progress.py``.
- :class:`Reporter` is what a command hands to a pipeline as its ``progress`` callback: ``reporter(msg)`` prints
  ``[  12.3 s] msg`` (clearing a bar that is being drawn), ``reporter.bar(label)`` makes a :class:`Progress`.
  Pipelines call :func:`bar_of` on whatever callback they got, which gives a silent bar for a plain callable.
  ``enabled=False`` (``--quiet``, ``--json``) silences both.

Pure Python: the command parsers may import it without pulling in numpy.
"""

from __future__ import annotations

import sys
import time
from typing import Callable

BAR_WIDTH = 28
"""Characters of the bar on a terminal."""
REDRAW_S = 0.1
"""Fewest seconds between two redraws on a terminal (ten a second reads as smooth and costs nothing)."""


def _is_tty(stream) -> bool:
    return bool(getattr(stream, "isatty", lambda: False)())


class Progress:
    """``progress(done, total)`` callback that draws a bar; call :meth:`close` when the step ends (or use it as a
    context manager)."""

    def __init__(self, label: str, stream=None, enabled: bool = True, quiet_seconds: float = 5.0,
                 line_seconds: float = 10.0, clock: Callable[[], float] = time.monotonic):
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.tty = _is_tty(self.stream)
        self.quiet_seconds = quiet_seconds
        self.line_seconds = line_seconds
        self.clock = clock
        self.t0 = clock()
        self._last = -1.0
        self._drawn = False
        self.done = 0
        self.total = 0

    def __call__(self, done: int, total: int) -> None:
        self.done, self.total = done, total
        if not self.enabled:
            return
        now = self.clock()
        elapsed = now - self.t0
        frac = min(max(done / total, 0.0), 1.0) if total else 1.0
        if self.tty:
            if now - self._last < REDRAW_S and frac < 1.0:
                return
            filled = int(round(frac * BAR_WIDTH))
            self.stream.write(f"\r{self.label} [{'#' * filled}{'.' * (BAR_WIDTH - filled)}] {100 * frac:3.0f} %  "
                              f"{elapsed:5.1f} s")
            self.stream.flush()
            self._drawn = True
        else:
            if elapsed < self.quiet_seconds or (self._last >= 0 and now - self._last < self.line_seconds):
                return
            self.stream.write(f"{self.label}: {done}/{total} ({100 * frac:.0f} %) after {elapsed:.0f} s\n")
            self.stream.flush()
        self._last = now

    def clear(self) -> None:
        """Wipe the bar's line on a terminal (before another message is printed); the next call redraws it."""
        if self.enabled and self.tty and self._drawn:
            self.stream.write("\r\033[K")
            self.stream.flush()
            self._last = -1.0

    def close(self) -> None:
        """End the bar's line (terminal) or say how long a long step took."""
        if not self.enabled:
            return
        elapsed = self.clock() - self.t0
        if self.tty and self._drawn:
            self.stream.write(f"\r{self.label} [{'#' * BAR_WIDTH}] 100 %  {elapsed:5.1f} s\n")
            self.stream.flush()
        elif not self.tty and self._last >= 0:
            self.stream.write(f"{self.label}: done in {elapsed:.0f} s\n")
            self.stream.flush()
        self.enabled = False

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Reporter:
    """A command's progress callback: timestamped messages and per-step bars on ``stream`` (stderr)."""

    def __init__(self, stream=None, enabled: bool = True, clock: Callable[[], float] = time.perf_counter):
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.clock = clock
        self.t0 = clock()
        self._bar: Progress | None = None

    def __call__(self, msg: str) -> None:
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.clear()
        self.stream.write(f"[{self.clock() - self.t0:6.1f} s] {msg}\n")
        self.stream.flush()
        if self._bar is not None and self._bar.total:
            self._bar(self._bar.done, self._bar.total)

    def bar(self, label: str) -> Progress:
        """A bar for one step (closing the previous one)."""
        if self._bar is not None:
            self._bar.close()
        self._bar = Progress(label, self.stream, self.enabled)
        return self._bar


def bar_of(progress, label: str) -> Progress:
    """The bar of a pipeline's ``progress`` callback (:meth:`Reporter.bar`), or a silent one when it has none."""
    make = getattr(progress, "bar", None)
    return make(label) if callable(make) else Progress(label, enabled=False)
