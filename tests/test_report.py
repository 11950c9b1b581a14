"""The calibration report renders: written for a REAL calibrate output of the bundled demo session (calibrated
once per test session, see tests/demo_output.py) and for edge cases built through the typed details record
(tests/report_fixture.py), opened in headless Chromium, and checked from the rendered DOM (every section, one pose
row per camera, every image a non-empty embedded PNG of its declared size). The screenshot goes to
out/test-artifacts/report.png.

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

from demo_output import calibrated_demo, copy_output
from lasercal.model.details import DETAILS_NAME, load_details
from lasercal.report import write_report
from lasercal.report.figures import png_size
from lasercal.report.html import SECTIONS
from report_fixture import edge_case_output

pytestmark = pytest.mark.slow   # reports of calibrations are written and rendered

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))

import browser  # noqa: E402  (tools/browser.py)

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
def demo_out(tmp_path_factory):
    """The real calibrate output of the demo (report.html written by lasercal calibrate itself); read only."""
    return calibrated_demo(tmp_path_factory)


@pytest.fixture(scope="module")
def edge_dir(demo_out, tmp_path_factory):
    """The demo output with one outlier, a skipped visible image, an unmatched fiducial, a spurious detection and
    a repeatability result, written through the typed record, and its report."""
    out = edge_case_output(demo_out, tmp_path_factory.mktemp("edge") / "out", outlier=True, skipped="c004",
                           unmatched_fiducial="F6", spurious=True, repeatability=True, seed=3)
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
def test_report_renders_in_chromium(demo_out, chromium):
    """The report lasercal calibrate wrote for the demo: what the details record holds is on the page."""
    page = demo_out / "report.html"
    details = load_details(demo_out / DETAILS_NAME)
    t0 = time.monotonic()
    dom_text = browser.dump_dom(chromium, page)
    dom = parse(dom_text)
    # every section heading, in the rendered DOM
    for sid, title in SECTIONS:
        assert dom.headings.get(f"h-{sid}", "").strip() == title, sid
    # one pose / sigma row per camera, in calibration.yaml's order
    assert [r.get("data-camera") for r in dom.rows["pose-table"] if r.get("class") == "pose-row"] == \
        ["visible", "thermal"]
    assert re.search(r"± \d+\.\d\d mm", dom_text) and re.search(r"± \d+\.\d\d mrad", dom_text)
    # figures (RMS per capture, residuals per camera, scene; the demo has no repeatability) + every image
    n_images = sum(len(c.cameras) for c in details.captures.values())
    assert n_images == 11  # 8 thermal and 3 visible
    _check_images(dom, 1 + 2 + 1 + n_images)
    shots = [im for im in dom.images if im.get("class") == "shot"]
    assert len(shots) == n_images
    assert not dom.external, f"the report must be self-contained, found {dom.external[:3]}"
    # tables of the other sections: rows from the record
    assert len(dom.rows["fiducial-table"]) == 1 + len(details.scan.fiducials) + len(details.scan.unmatched_fiducials)
    assert len(dom.rows["target-table"]) == 1 + len(details.targets)
    assert len(dom.rows["input-hashes"]) == 1 + len(details.provenance.inputs)
    assert "outlier-table" not in dom.rows and not details.diagnostics.outliers
    assert details.provenance.command in dom_text and "sha256:" in dom_text
    for tid, t in details.targets.items():
        assert f"{t.xyz_body[0]:.4f} m" in dom_text, tid

    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    shot = browser.screenshot(chromium, page, ARTIFACTS / "report.png")
    print(f"\nchromium: DOM and screenshot in {time.monotonic() - t0:.1f} s -> {shot}")
    import cv2

    img = cv2.imread(str(shot))
    assert img is not None and img.shape[:2] == (4000, 1400)
    assert img.std() > 20, "screenshot is blank"
    # the header band is the report's blue, not an error page
    assert np.allclose(img[20, 700], (0x79, 0x4E, 0x1F), atol=8)


def test_report_edge_cases(edge_dir):
    """Outlier, skipped image, unmatched fiducial, spurious detection, repeatability: each where it belongs."""
    html_text = (edge_dir / "report.html").read_text()
    dom = parse(html_text)
    for sid, _ in SECTIONS:
        assert f"h-{sid}" in dom.headings, sid
    details = load_details(edge_dir / DETAILS_NAME)
    assert len(dom.rows["fiducial-table"]) == 1 + 6  # header + F1..F5 matched + F6 not found
    assert "not found in the scan" in html_text
    assert len(dom.rows["outlier-table"]) == 1 + 1
    assert len(dom.rows["skipped-table"]) == 1 + 1 and "image saturated" in html_text
    assert details.diagnostics.outliers[0].target in html_text
    # figures + repeatability + 11 images (the skipped one is drawn without marks)
    _check_images(dom, 1 + 2 + 1 + 1 + 11)
    assert "repeatability not available" not in html_text
    assert "10 of 11 images used" in html_text


@pytest.mark.slow
def test_report_without_details_still_renders(demo_out, tmp_path, chromium):
    """Only calibration.yaml: every section is there, the missing parts say 'not available'."""
    out = copy_output(demo_out, tmp_path / "out", ("calibration.yaml",))
    write_report(out)
    dom_text = browser.dump_dom(chromium, out / "report.html")
    dom = parse(dom_text)
    for sid, title in SECTIONS:
        assert dom.headings.get(f"h-{sid}", "").strip() == title, sid
    assert [r.get("data-camera") for r in dom.rows["pose-table"] if r.get("class") == "pose-row"] == \
        ["visible", "thermal"]
    assert dom_text.count("not available") >= 5
    assert f"{DETAILS_NAME} is missing" in dom_text
    _check_images(dom, 1)


def test_report_with_sparse_details(demo_out, tmp_path):
    """A record with empty optional parts (no targets, intrinsics, provenance, diagnostics; a moved image): no
    crash, 'not available' shown."""
    out = edge_case_output(demo_out, tmp_path / "out", sparse_details=True)
    html_text = write_report(out).read_text()
    dom = parse(html_text)
    assert set(f"h-{sid}" for sid, _ in SECTIONS) <= set(dom.headings)
    assert "image not found" in html_text and "not available" in html_text
    _check_images(dom, 5)
    assert (out / "report.png").stat().st_size > 10_000


def test_summary_png(demo_out):
    import cv2

    img = cv2.imread(str(demo_out / "report.png"))
    assert img is not None and img.shape[1] > img.shape[0] > 1000  # landscape page
    assert img.std() > 20


def _cli_report(out):
    return subprocess.run([sys.executable, "-m", "lasercal", "report", str(out)], capture_output=True, text=True,
                          cwd=ROOT)


def test_bad_details_are_an_error(demo_out, tmp_path):
    """Another schema_version, a renamed key, invalid JSON: one error line naming the file and the key."""
    out = copy_output(demo_out, tmp_path / "out", ("calibration.yaml", DETAILS_NAME))
    path = out / DETAILS_NAME
    good = json.loads(path.read_text())
    for change, words in ((lambda d: d.update(schema_version=7), ["schema_version", "not supported"]),
                          (lambda d: d["joint"].update(rms=d["joint"].pop("per_camera")), ["joint.per_camera"]),
                          (None, ["not valid JSON"])):
        if change is None:
            path.write_text(json.dumps(good)[:-20])
        else:
            d = json.loads(json.dumps(good))
            change(d)
            path.write_text(json.dumps(d))
        r = _cli_report(out)
        assert r.returncode == 2, r.stderr
        assert r.stderr.startswith("error: ") and len(r.stderr.splitlines()) == 1, r.stderr
        assert str(path) in r.stderr and all(w in r.stderr for w in words), r.stderr
    assert not (out / "report.html").exists()


def test_report_cli(demo_out, tmp_path):
    out = copy_output(demo_out, tmp_path / "out", ("calibration.yaml", DETAILS_NAME))
    r = _cli_report(out)
    assert r.returncode == 0, r.stderr
    assert (out / "report.html").is_file() and (out / "report.png").is_file()
    r = _cli_report(tmp_path / "nowhere")
    assert r.returncode == 2 and r.stderr.startswith("error: ")


def test_missing_report_dependency_is_reported(tmp_path, monkeypatch, capsys):
    """lasercal calibrate writes its results, then says why report.html is missing (not silently)."""
    from lasercal.commands.calibrate import write_report_or_say_why

    monkeypatch.setitem(sys.modules, "lasercal.report.html", None)  # the import fails as without matplotlib
    write_report_or_say_why(tmp_path)
    err = capsys.readouterr().err
    assert "report.html not written" in err and f"lasercal report {tmp_path}" in err
    assert not (tmp_path / "report.html").exists()
