"""The command-line progress bar (lasercal.commands.progress): a redrawn bar on a terminal, plain lines only on long
runs elsewhere, nothing when disabled (--json)."""

from __future__ import annotations

import io

from lasercal.commands.progress import Progress


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_bar_on_a_terminal():
    out = _Tty()
    bar = Progress("reading scan.e57", stream=out)
    for k in range(0, 101, 50):
        bar(k, 100)
    bar.close()
    text = out.getvalue()
    assert text.startswith("\rreading scan.e57 [") and "100 %" in text and text.endswith("\n")


def test_plain_lines_only_when_long():
    out = io.StringIO()
    bar = Progress("finding targets", stream=out)
    bar(50, 100)
    bar.close()
    assert out.getvalue() == ""  # a short step on a log: silent
    out = io.StringIO()
    bar = Progress("finding targets", stream=out, quiet_seconds=0.0, line_seconds=0.0)
    bar(50, 100)
    bar.close()
    assert out.getvalue().splitlines()[0] == "finding targets: 50/100 (50 %) after 0 s"
    assert "done in" in out.getvalue()


def test_disabled_writes_nothing():
    out = _Tty()
    bar = Progress("x", stream=out, enabled=False)
    bar(1, 2)
    bar.close()
    assert out.getvalue() == ""
