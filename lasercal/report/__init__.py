"""The calibration report: ``write_report(OUT)`` writes ``OUT/report.html`` (self-contained, images embedded) and
``OUT/report.png`` (a one-page summary) from ``OUT/calibration.yaml`` and ``OUT/calibration_details.json``.

:mod:`lasercal.report.figures` draws the figures (matplotlib Agg / OpenCV, PNG bytes); :mod:`lasercal.report.html`
reads the results and lays out the page. Heavy imports happen on first use of :func:`write_report`.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["write_report", "SECTIONS", "REPORT_HTML", "REPORT_PNG"]

REPORT_HTML = "report.html"
REPORT_PNG = "report.png"


def write_report(out_dir) -> Path:
    """Write OUT/report.html and OUT/report.png; returns the path of report.html (see lasercal.report.html)."""
    from .html import write_report as _write

    return _write(out_dir)


def __getattr__(name):
    if name == "SECTIONS":
        from .html import SECTIONS

        return SECTIONS
    raise AttributeError(name)
