"""The calibration report renders: written for a fake calibration of the bundled demo session, opened in headless
Chromium, and checked from the rendered DOM (every section, one pose row per camera, every image a non-empty
embedded PNG of its declared size). The screenshot goes to out/test-artifacts/report.png.

Chromium is Debian's ``chromium`` package; when it is missing and the tests run as root it is installed here
(tools/browser.py), otherwise the browser tests are skipped with the reason.
"""

from __future__ import annotations

import base64
import json
import re
import subprocess
import sys
import time
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from lasercal.report import write_report
from lasercal.report.figures import png_size
from lasercal.report.html import SECTIONS

pytestmark = pytest.mark.slow   # reports of calibrations are written and rendered

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))
sys.path.insert(0, str(ROOT))

import browser  # noqa: E402  (tools/browser.py)
from tests.report_fixture import build_report_fixture  # noqa: E402

ARTIFACTS = ROOT / "out" / "test-artifacts"


class _Dom(HTMLParser):
    """The parts of a page the checks need: headings by id, <img> attributes, rows of tables by id."""

    def __init__(self):
        super().__init__()
        self.headings, self.images, self.rows, self.external = {}, [], {}, []
        self._h = None
        self._tables = []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag in ("h2", "h3") and a.get("id"):
            self._h = a["id"]
            self.headings[self._h] = ""
        elif tag == "img":
            self.images.append(a)
        elif tag == "table":
            self._tables.append(a.get("id"))
        elif tag == "tr" and self._tables and self._tables[-1]:
            self.rows.setdefault(self._tables[-1], []).append(a)
        if tag in ("script", "link", "iframe", "object", "embed") or any(
                k in ("src", "href") and v and not v.startswith(("data:", "#")) for k, v in attrs):
            self.external.append((tag, a))

    def handle_endtag(self, tag):
        if tag in ("h2", "h3"):
            self._h = None
        elif tag == "table" and self._tables:
            self._tables.pop()

    def handle_data(self, data):
        if self._h:
            self.headings[self._h] += data


def parse(html_text: str) -> _Dom:
    dom = _Dom()
    dom.feed(html_text)
    return dom


@pytest.fixture(scope="module")
def report_dir(tmp_path_factory):
    out = build_report_fixture(tmp_path_factory.mktemp("report") / "out", seed=3)
    t0 = time.monotonic()
    write_report(out)
    print(f"\nwrite_report: {time.monotonic() - t0:.1f} s")
    return out


@pytest.fixture(scope="module")
def chromium():
    try:
        path, seconds = browser.ensure_chromium()
    except browser.BrowserUnavailable as exc:
        pytest.skip(f"headless Chromium unavailable: {exc}")
    if seconds:
        print(f"\ninstalled chromium in {seconds:.1f} s")
    return path


def _check_images(dom: _Dom, min_count: int) -> None:
    pngs = [im for im in dom.images if im.get("src", "").startswith("data:image/png;base64,")]
    assert len(pngs) == len(dom.images), "every <img> must be an embedded PNG"
    assert len(pngs) >= min_count
    for im in pngs:
        data = base64.b64decode(im["src"].split(",", 1)[1], validate=True)
        assert len(data) > 1000, im.get("alt")
        assert png_size(data) == (int(im["width"]), int(im["height"])), im.get("alt")


@pytest.mark.slow
def test_report_renders_in_chromium(report_dir, chromium):
    page = report_dir / "report.html"
    t0 = time.monotonic()
    dom_text = browser.dump_dom(chromium, page)
    dom = parse(dom_text)
    # every section heading, in the rendered DOM
    for sid, title in SECTIONS:
        assert dom.headings.get(f"h-{sid}", "").strip() == title, sid
    # one pose / sigma row per camera, in calibration.yaml's order
    cameras = ["visible", "thermal"]
    assert [r.get("data-camera") for r in dom.rows["pose-table"] if r.get("class") == "pose-row"] == cameras
    assert re.search(r"± \d+\.\d\d mm", dom_text) and re.search(r"± \d+\.\d\d mrad", dom_text)
    # figures + 8 thermal and 3 visible images of the demo session
    figures_n = 1 + 2 + 1 + 1  # RMS per capture, residuals per camera, scene, repeatability
    _check_images(dom, figures_n + 11)
    shots = [im for im in dom.images if im.get("class") == "shot"]
    assert len(shots) == 11
    assert not dom.external, f"the report must be self-contained, found {dom.external[:3]}"
    # tables of the other sections
    assert len(dom.rows["fiducial-table"]) == 1 + 6  # header + F1..F6 (F6 not found)
    assert len(dom.rows["outlier-table"]) == 1 + 1
    assert "lasercal calibrate" in dom_text and "sha256:" in dom_text

    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    shot = browser.screenshot(chromium, page, ARTIFACTS / "report.png")
    print(f"\nchromium: DOM and screenshot in {time.monotonic() - t0:.1f} s -> {shot}")
    import cv2

    img = cv2.imread(str(shot))
    assert img is not None and img.shape[:2] == (4000, 1400)
    assert img.std() > 20, "screenshot is blank"
    # the header band is the report's blue, not an error page
    assert np.allclose(img[20, 700], (0x79, 0x4E, 0x1F), atol=8)


@pytest.mark.slow
def test_report_without_details_still_renders(tmp_path, chromium):
    """Only calibration.yaml: every section is there, the missing parts say 'not available'."""
    out = build_report_fixture(tmp_path / "out", seed=4, repeatability=False)
    (out / "calibration_details.json").unlink()
    write_report(out)
    dom_text = browser.dump_dom(chromium, out / "report.html")
    dom = parse(dom_text)
    for sid, title in SECTIONS:
        assert dom.headings.get(f"h-{sid}", "").strip() == title, sid
    assert [r.get("data-camera") for r in dom.rows["pose-table"] if r.get("class") == "pose-row"] == \
        ["visible", "thermal"]
    assert dom_text.count("not available") >= 5
    _check_images(dom, 1)


def test_report_with_sparse_details(tmp_path):
    """Optional keys absent, odd values: no crash, 'not available' shown."""
    out = build_report_fixture(tmp_path / "out", seed=5, repeatability=False, outlier=False, skipped=None,
                               unmatched_fiducial=None, spurious=False)
    path = out / "calibration_details.json"
    d = json.loads(path.read_text())
    for k in ("inputs", "targets", "diagnostics", "time"):
        d.pop(k)
    d["scan"] = {"file": d["scan"]["file"]}
    d["cameras"] = {}
    first = next(iter(d["captures"].values()))
    first["cameras"]["thermal"]["image"] = str(tmp_path / "moved.png")
    first["cameras"]["thermal"].pop("residuals_px")
    path.write_text(json.dumps(d))
    html_text = write_report(out).read_text()
    dom = parse(html_text)
    assert set(f"h-{sid}" for sid, _ in SECTIONS) <= set(dom.headings)
    assert "image not found" in html_text and "not available" in html_text
    _check_images(dom, 5)
    assert (out / "report.png").stat().st_size > 10_000


def test_summary_png(report_dir):
    import cv2

    img = cv2.imread(str(report_dir / "report.png"))
    assert img is not None and img.shape[1] > img.shape[0] > 1000  # landscape page
    assert img.std() > 20


def test_bad_details_schema_is_an_error(tmp_path):
    out = build_report_fixture(tmp_path / "out", seed=6, repeatability=False)
    path = out / "calibration_details.json"
    d = json.loads(path.read_text())
    d["schema_version"] = 7
    path.write_text(json.dumps(d))
    r = subprocess.run([sys.executable, "-m", "lasercal", "report", str(out)], capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.startswith("error: ") and "schema_version" in r.stderr and len(r.stderr.splitlines()) == 1


def test_report_cli(tmp_path):
    out = build_report_fixture(tmp_path / "out", seed=7)
    r = subprocess.run([sys.executable, "-m", "lasercal", "report", str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert (out / "report.html").is_file() and (out / "report.png").is_file()
    r = subprocess.run([sys.executable, "-m", "lasercal", "report", str(tmp_path / "nowhere")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.startswith("error: ")
