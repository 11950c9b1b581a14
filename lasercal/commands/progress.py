"""A progress bar for long command-line steps, on stderr.

On a terminal it redraws one line (``label [#####.....]  52 %  3.1 s``) at most ten times a second; elsewhere (a log
file, CI) it stays silent for the first ``quiet_seconds`` and then writes a plain line every ``line_seconds``, so
short runs print nothing and long ones show they are alive. ``enabled=False`` (``--json``, ``--quiet``) silences it.
Pure Python: the command parsers may import it without pulling in numpy.
"""

from __future__ import annotations

import sys
import time

BAR_WIDTH = 28
"""Characters of the bar on a terminal."""


class Progress:
    """``progress(done, total)`` callback that draws a bar; call :meth:`close` when the step ends."""

    def __init__(self, label: str, stream=None, enabled: bool = True, quiet_seconds: float = 5.0,
                 line_seconds: float = 10.0):
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.quiet_seconds = quiet_seconds
        self.line_seconds = line_seconds
        self.t0 = time.monotonic()
        self._last = -1.0
        self._drawn = False

    def __call__(self, done: int, total: int) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        elapsed = now - self.t0
        frac = min(max(done / total, 0.0), 1.0) if total else 1.0
        if self.tty:
            if now - self._last < 0.1 and frac < 1.0:
                return
            filled = int(round(frac * BAR_WIDTH))
            self.stream.write(f"\r{self.label} [{'#' * filled}{'.' * (BAR_WIDTH - filled)}] {100 * frac:3.0f} %  "
                              f"{elapsed:5.1f} s")
            self.stream.flush()
            self._drawn = True
        else:
            if elapsed < self.quiet_seconds or now - self._last < self.line_seconds:
                return
            self.stream.write(f"{self.label}: {100 * frac:3.0f} % after {elapsed:.0f} s\n")
            self.stream.flush()
        self._last = now

    def close(self) -> None:
        """End the bar's line (terminal) or say how long a long step took."""
        if not self.enabled:
            return
        elapsed = time.monotonic() - self.t0
        if self.tty and self._drawn:
            self.stream.write(f"\r{self.label} [{'#' * BAR_WIDTH}] 100 %  {elapsed:5.1f} s\n")
            self.stream.flush()
        elif not self.tty and self._last >= 0:
            self.stream.write(f"{self.label}: done in {elapsed:.0f} s\n")
            self.stream.flush()
