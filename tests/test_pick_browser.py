"""``lasercal pick`` in a real browser: Playwright driving headless Chromium (Debian's package, installed by
tools/browser.py when missing, as the report test does; skipped with the reason only when it cannot be had).

Opens the workbench on a picks session of the demo, places a point in the scan panorama and points in the images
(by clicking where given pixels are on screen), snaps one to a detected target, drags one, deletes one, saves, and
checks the files' contents; then reloads the page and finds the picks again.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from lasercal.model import load_session
from lasercal.model.picks import read_image_picks
from lasercal.scan.picks import read_picks

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))
sys.path.insert(0, str(ROOT / "tests"))

import browser  # noqa: E402  (tools/browser.py)

ARTIFACTS = ROOT / "out" / "test-artifacts"


@pytest.fixture(scope="module")
def chromium():
    pytest.importorskip("playwright.sync_api", reason="the playwright package is not installed (pip install "
                                                      "playwright; its own browser download is not needed)")
    try:
        path, seconds = browser.ensure_chromium()
    except browser.BrowserUnavailable as exc:
        pytest.skip(f"no headless Chromium: {exc}")
    if seconds:
        print(f"\ninstalled chromium in {seconds:.1f} s")
    return path


@pytest.fixture()
def served(tmp_path):
    from lasercal.pipeline.workbench import Workbench
    from lasercal.web.server import Server
    from test_pick_server import make_session

    s = make_session(tmp_path / "s")
    wb = Workbench(load_session(s))
    srv = Server(wb).start()
    yield s, wb, srv
    srv.stop()


def client_xy(page, view: str, x: float, y: float):
    return page.evaluate("([v, x, y]) => lasercal.toClient(v, x, y)", [view, x, y])


def zoom_at(page, view: str, x: float, y: float, steps: int = 2):
    cx, cy = client_xy(page, view, x, y)
    page.mouse.move(cx, cy)
    for _ in range(steps):
        page.mouse.wheel(0, -600)
        page.wait_for_timeout(50)


def open_page(pw, chromium, url):
    b = pw.chromium.launch(executable_path=chromium, args=list(browser.FLAGS))
    # the page's CSP forbids eval: Playwright's string predicates need it bypassed (the test's code, not the page's)
    page = b.new_page(viewport={"width": 1600, "height": 1000}, bypass_csp=True)
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("requestfailed", lambda r: errors.append(f"{r.url}: {r.failure}"))
    page.on("response", lambda r: errors.append(f"{r.status} {r.url}") if r.status >= 400 else None)
    page.goto(url)
    page.wait_for_function("window.lasercal && window.lasercal.ready()", timeout=60_000)
    return b, page, errors


def test_place_snap_drag_delete_save_reload(served, chromium):
    from playwright.sync_api import sync_playwright

    s, wb, srv = served
    truth = yaml.safe_load((s / "truth.yaml").read_text())
    seen = truth["captures"]["c001"]["cameras"]["thermal"]["targets_px"]
    ids = sorted(seen)
    pano = wb.panoramas[0]
    yy, xx = np.nonzero(pano.index >= 0)
    k = int(np.argmin((xx - 600) ** 2 + (yy - 250) ** 2))       # a surface pixel in the lower middle
    px, py = int(xx[k]), int(yy[k])
    expected_xyz = wb.scan.points[pano.index[py, px]]
    wb.image_png("c002", "thermal")                            # start the detector on c002 and wait for it
    wb.wait_for_detections()
    det_uv, det_sigma, _ = wb.detections("c002", "thermal")[0]

    with sync_playwright() as pw:
        b, page, errors = open_page(pw, chromium, srv.url)
        page.uncheck("#snap")
        # 1. the scan: a click in the zoomed panorama is the scan point there, a new label P1
        zoom_at(page, "pano", px, py)
        page.mouse.click(*client_xy(page, "pano", px, py))
        page.wait_for_function("lasercal.state().targets.some(t => t.id === 'P1')")
        # 2. an image: the label, then its point; the label advances by itself
        page.click(f"#labels button[data-id='{ids[0]}']")
        for i in ids[:3]:
            page.evaluate("id => lasercal.setActive(id)", i)
            page.mouse.click(*client_xy(page, "c001/thermal", *seen[i]))
            page.wait_for_function("([c, id]) => lasercal.state().captures[0].cameras.find(k => k.camera === c)"
                                   ".picks.some(p => p.id === id)", arg=["thermal", i])
        # 3. drag the second pick by 6 image px to the right; delete the third
        a = client_xy(page, "c001/thermal", *seen[ids[1]])
        b2 = client_xy(page, "c001/thermal", seen[ids[1]][0] + 6.0, seen[ids[1]][1])
        page.mouse.move(*a)
        page.mouse.down()
        page.mouse.move(*b2, steps=8)
        page.mouse.up()
        page.wait_for_function("([u]) => lasercal.state().captures[0].cameras.find(k => k.camera === 'thermal')"
                               ".picks.some(p => Math.abs(p.uv[0] - u) < 1.5)", arg=[seen[ids[1]][0] + 6.0])
        page.mouse.click(*client_xy(page, "c001/thermal", *seen[ids[2]]))      # select it
        page.keyboard.press("Delete")
        page.wait_for_function("([id]) => !lasercal.state().captures[0].cameras.find(k => k.camera === "
                               "'thermal').picks.some(p => p.id === id)", arg=[ids[2]])
        tol = 1.0 / page.evaluate("lasercal.viewers['c001/thermal'].scale") + 0.05   # one screen px, image px
        # 4. snap in another capture's image: 2 px off a detected target takes its centre and sigma
        page.check("#snap")
        page.select_option("#capture", "c002")
        page.wait_for_function("window.lasercal.ready()")
        page.evaluate("id => lasercal.setActive(id)", "P1")
        page.mouse.click(*client_xy(page, "c002/thermal", det_uv[0] + 2.0, det_uv[1]))
        page.wait_for_function("lasercal.state().captures[1].cameras[0].picks.length === 1")
        assert "unsaved" in page.inner_text("#saved")
        # 5. save
        page.click("#save")
        page.wait_for_function("document.getElementById('saved').textContent === 'saved'")
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "pick_workbench.png"))

        # the files
        scan = dict(read_picks(s / "picks" / "scan_picks.txt"))
        assert np.abs(scan["P1"] - expected_xyz).max() < 1e-9, (scan["P1"], expected_xyz)
        assert len(scan) == len(truth["targets"]) + 1
        c1 = read_image_picks(s / "picks" / "c001_thermal.csv")
        assert c1.ids == ids[:2]
        assert np.hypot(*(np.array(c1.picks[0].uv) - seen[ids[0]])) < tol
        assert abs(c1.picks[1].uv[0] - (seen[ids[1]][0] + 6.0)) < tol and abs(c1.picks[1].uv[1]
                                                                               - seen[ids[1]][1]) < tol
        assert c1.picks[0].sigma_px is None
        c2 = read_image_picks(s / "picks" / "c002_thermal.csv")
        assert c2.ids == ["P1"] and np.allclose(c2.picks[0].uv, det_uv, atol=1e-4)
        assert np.allclose(c2.picks[0].sigma_px, det_sigma, rtol=1e-3)
        sess = load_session(s)
        assert sess.capture("c001").picks["thermal"] == s / "picks" / "c001_thermal.csv"
        assert sess.scan_targets.file == s / "picks" / "scan_picks.txt"

        # 6. reload: the page shows them again (from the saved files)
        page.reload()
        page.wait_for_function("window.lasercal && window.lasercal.ready()", timeout=60_000)
        st = page.evaluate("lasercal.state()")
        assert st["saved"] and any(t["id"] == "P1" and t["source"] == "picked" for t in st["targets"])
        th = next(c for c in st["captures"][0]["cameras"] if c["camera"] == "thermal")
        assert [p["id"] for p in th["picks"]] == ids[:2]
        assert page.locator("#labels button[data-id='P1']").count() == 1
        assert "2 picks" in page.inner_text("#pose-thermal")
        b.close()
    assert not errors, errors


def test_live_pose_and_reload_keeps_unsaved_picks(served, chromium):
    """Four picks in an image: the page shows the pose and residuals. Reloading WITHOUT saving keeps them (the
    journal), and a new server on the same session (a crash) restores them."""
    from playwright.sync_api import sync_playwright

    from lasercal.pipeline.workbench import Workbench

    s, wb, srv = served
    truth = yaml.safe_load((s / "truth.yaml").read_text())
    seen = truth["captures"]["c001"]["cameras"]["thermal"]["targets_px"]
    ids = sorted(seen)[:5]
    with sync_playwright() as pw:
        b, page, errors = open_page(pw, chromium, srv.url)
        page.uncheck("#snap")
        for i in ids:
            page.evaluate("id => lasercal.setActive(id)", i)
            page.mouse.click(*client_xy(page, "c001/thermal", *seen[i]))
            page.wait_for_function("([id]) => lasercal.state().captures[0].cameras.find(k => k.camera === "
                                   "'thermal').picks.some(p => p.id === id)", arg=[i])
        text = page.inner_text("#pose-thermal")
        assert "pose from 5 of 5 picks" in text, text
        page.reload()
        page.wait_for_function("window.lasercal && window.lasercal.ready()", timeout=60_000)
        th = next(c for c in page.evaluate("lasercal.state()")["captures"][0]["cameras"] if c["camera"] == "thermal")
        assert [p["id"] for p in th["picks"]] == ids and not page.evaluate("lasercal.state()")["saved"]
        b.close()
    assert not errors, errors
    again = Workbench(load_session(s))
    assert [p.id for p in again.image_picks[("c001", "thermal")]] == ids and not again.saved
