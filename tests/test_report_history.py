"""The report's "Thermal 3D model" and "Check without targets (verify)" sections render from an output folder's
history: a REAL calibrate output of the demo (tests/demo_output.py, copied with its history), then ``lasercal
colorize`` and ``lasercal verify`` run against its calibration.yaml, which keep their results as 'colorize' and
'verify' versions; the report written afterwards must embed the rendered thermal model and one overlay per image
verify checked, with the numbers of those versions. Before colorize and verify ran, the same sections must say that
nothing is kept (so a report that ignored the history, or always showed a placeholder, fails here).
"""

from __future__ import annotations

import base64
import json
import re
import shutil
from pathlib import Path

import pytest

from demo_output import DEMO, calibrated_demo
from lasercal.cli import main
from lasercal.model.history import latest
from lasercal.report import write_report
from lasercal.report.figures import png_size
from lasercal.report.verify_fig import overlay_name

pytestmark = pytest.mark.slow   # a calibrate output, colorize and verify of the demo session


def _section(html_text: str, sid: str) -> str:
    """The HTML of ``<section id="sid">`` (asserting it is there once)."""
    found = re.findall(rf'<section id="{sid}">(.*?)</section>', html_text, flags=re.S)
    assert len(found) == 1, f"section {sid!r} appears {len(found)} times"
    return found[0]


def _pngs(section_html: str) -> dict[str, bytes]:
    """{alt: PNG bytes} of the section's embedded images."""
    out = {}
    for alt, b64 in re.findall(r'<img[^>]*alt="([^"]*)"[^>]*src="data:image/png;base64,([^"]+)"', section_html):
        out[alt] = base64.b64decode(b64, validate=True)
    return out


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    """A copy of the demo's calibrate output, history included (the shared one is never modified)."""
    src = calibrated_demo(tmp_path_factory)
    dst = tmp_path_factory.mktemp("report_history") / "out"
    shutil.copytree(src, dst, symlinks=True)
    return dst


def test_sections_render_from_the_history(out, tmp_path):
    cal = out / "calibration.yaml"
    html_before = write_report(out).read_text()
    for sid in ("thermal_model", "verify"):
        assert "not available" in _section(html_before, sid) and not _pngs(_section(html_before, sid)), sid

    model = tmp_path / "model.ply"
    assert main(["colorize", str(DEMO), "--calibration", str(cal), "--out", str(model), "--quiet"]) == 0
    rc = main(["verify", str(DEMO), "--calibration", str(cal), "--json", "--quiet"])
    assert rc in (0, 1, 2)      # the verdict is not what is tested here; what is kept and shown is
    v_col, v_ver = latest(out, "colorize"), latest(out, "verify")
    assert v_col is not None and v_ver is not None, "colorize and verify keep their results in OUT/history"
    checked = json.loads((v_ver.path / "verify.json").read_text())

    html_text = write_report(out).read_text()
    thermal = _section(html_text, "thermal_model")
    assert "not available" not in thermal
    assert f"Colorize version {v_col.number}" in thermal and str(model.resolve()) in thermal
    figs = _pngs(thermal)
    assert list(figs) == ["thermal model"]
    assert figs["thermal model"] == (v_col.path / "thermal_model.png").read_bytes()
    w, h = png_size(figs["thermal model"])
    assert w > 600 and h > 400

    ver = _section(html_text, "verify")
    assert "not available" not in ver
    assert f"Verify version {v_ver.number}" in ver and f"<b>{checked['status']}</b>" in ver
    for cam, c in checked["cameras"].items():
        assert f"<td>{cam}</td><td>{c['status']}</td>" in ver, cam
    overlays = _pngs(ver)
    expected = {Path(overlay_name(cap, cam)).stem for cam, c in checked["cameras"].items() for cap in c["captures"]}
    assert expected and set(overlays) == expected
    for alt, png in overlays.items():
        assert png == (v_ver.path / f"{alt}.png").read_bytes() and min(png_size(png)) > 100, alt
