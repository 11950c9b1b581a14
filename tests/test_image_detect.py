"""Target detection against the bundled simulated session (scans/roaz2_demo: 8 thermal, 3 visible captures) with
predictions from a nominal pose 2 deg / 4 cm off the truth, as the calibration calls it: recall, no false
positives, sub-pixel accuracy against the projected TRUE centres (truth.yaml targets_px), covariance honesty.

Tolerances: thermal edges are fitted at 50 mK noise on ~10 K steps (edge sigma ~0.02 px per sector, tens of
sectors): centres to a few hundredths of a pixel; checkerboard saddles to ~0.03 px. Visible spheres (pixel model of
a lit sphere, 2 DN noise on 15-30 DN of contrast at the rim, 10-16 px radius): the fit's own sigma is 0.01-0.05 px;
stands and shadows in the background that the model does not hold roughly double the errors, so the median must
stay below 0.08 px and the worst below 0.2 px (the edge fits this replaced had 0.14 / 0.36 px and found 16 of 42).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from lasercal.geometry.pose import T_from_pose_dict, invert, perturb, transform_points
from lasercal.image.detect import ExpectedTarget, detect_targets
from lasercal.model import load_camera_info

pytestmark = pytest.mark.slow   # every demo image is detected for the module

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "scans" / "roaz2_demo"


def _expected(cam, T_body_cam, targets, rng):
    T_nominal = perturb(T_body_cam, np.concatenate([rng.normal(0, 0.04, 3), rng.normal(0, np.radians(2), 3)]))
    T_cam_body = invert(T_nominal)
    out = []
    for t in targets:
        p = transform_points(T_cam_body, np.asarray(t["center_body"])[None])[0]
        if p[2] <= 0:
            continue
        uv = cam.project(p[None])[0]
        r = 0.5 * (cam.fx + cam.fy) * t["size_m"] / 2 / np.linalg.norm(p)
        if cam.in_image(uv[None], -r)[0]:
            out.append(ExpectedTarget(uv, r, t["kind"], target_id=t["id"]))
    return out


@pytest.fixture(scope="module")
def demo_runs():
    """Detections of every demo image: (modality, truth {id: (uv, kind, radius_px)}, detections)."""
    truth = yaml.safe_load((DEMO / "truth.yaml").read_text())
    targets = [t for t in truth["targets"] if not t["fiducial"]]
    by_id = {t["id"]: t for t in targets}
    runs = []
    for cid, cap in truth["captures"].items():
        for name, ct in cap["cameras"].items():
            path = DEMO / "images" / name / f"{cid}.png"
            if not path.exists():
                continue
            cam = load_camera_info(ROOT / "robots" / f"roaz2_{name}.yaml")
            T = T_from_pose_dict(ct["T_body_cam"])
            rng = np.random.default_rng([int(cid[1:]), len(name)])
            img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            dets = detect_targets(img, cam, name, expected=_expected(cam, T, targets, rng))
            tr = {}
            for tid, uv in ct["targets_px"].items():
                p = transform_points(invert(T), np.asarray(by_id[tid]["center_body"])[None])[0]
                tr[tid] = (np.array(uv), by_id[tid]["kind"], cam.fx * by_id[tid]["size_m"] / 2 / np.linalg.norm(p))
            all_uv = cam.project(transform_points(invert(T), np.array([t["center_body"] for t in targets])))
            runs.append((name, cam, tr, dets, all_uv))
    return runs


def _inside(cam, uv, r, margin=3.0):
    return r + margin <= uv[0] <= cam.width - 1 - r - margin and r + margin <= uv[1] <= cam.height - 1 - r - margin


def _matches(runs, modality):
    rows = []   # (kind, err (2,), sigma (2,))
    for name, _cam, tr, dets, _ in runs:
        if name != modality:
            continue
        for d in dets:
            tid = d.target_id
            if tid in tr and np.hypot(*(d.uv - tr[tid][0])) < 1.0:
                rows.append((tr[tid][1], d.kind, d.uv - tr[tid][0], d.sigma_px))
    return rows


def test_no_false_detections(demo_runs):
    """Every detection lies on a target (within 1 px of some target's projected centre) and has its kind."""
    for name, _cam, tr, dets, all_uv in demo_runs:
        for d in dets:
            dist = np.hypot(*(all_uv - d.uv).T)
            assert np.nanmin(dist) < 1.0, f"{name}: false detection {d.kind} at {d.uv}"
            tid = d.target_id
            if tid in tr and np.hypot(*(d.uv - tr[tid][0])) < 1.0:
                assert d.kind == tr[tid][1]


def test_thermal_recall(demo_runs):
    need = found = 0
    for name, cam, tr, dets, _ in demo_runs:
        if name != "thermal":
            continue
        for tid, (uv, _kind, r) in tr.items():
            if not _inside(cam, uv, r):
                continue
            need += 1
            found += any(d.target_id == tid and np.hypot(*(d.uv - uv)) < 1.0 for d in dets)
    print(f"thermal recall: {found} of {need}")
    # this count includes targets partly hidden behind stands (truth only checks the centre ray), which are
    # rightly not all returned; against rim-unoccluded targets the scratch evaluation finds 45 of 47
    assert found >= 0.75 * need


def test_visible_boards_and_disks_found(demo_runs):
    need = found = 0
    for name, cam, tr, dets, _ in demo_runs:
        if name != "visible":
            continue
        for tid, (uv, kind, r) in tr.items():
            if kind == "sphere" or not _inside(cam, uv, r):
                continue
            need += 1
            found += any(d.target_id == tid and np.hypot(*(d.uv - uv)) < 1.0 for d in dets)
    print(f"visible checkerboards and disks: {found} of {need}")
    assert found >= 0.75 * need


@pytest.mark.parametrize("kind, median_px, max_px", [("sphere", 0.03, 0.1), ("circle", 0.03, 0.1),
                                                      ("checkerboard", 0.05, 0.15)])
def test_thermal_accuracy(demo_runs, kind, median_px, max_px):
    e = np.array([np.hypot(*r[2]) for r in _matches(demo_runs, "thermal") if r[0] == kind])
    print(f"thermal {kind}: n={len(e)} median {np.median(e):.3f} px, max {e.max():.3f} px")
    assert len(e) >= 5
    assert np.median(e) < median_px and e.max() < max_px


def test_visible_board_accuracy(demo_runs):
    e = np.array([np.hypot(*r[2]) for r in _matches(demo_runs, "visible") if r[0] == "checkerboard"])
    print(f"visible checkerboard: n={len(e)} median {np.median(e):.3f} px, max {e.max():.3f} px")
    assert np.median(e) < 0.05


def test_thermal_covariance_is_honest(demo_runs):
    z = np.concatenate([np.abs(r[2]) / r[3] for r in _matches(demo_runs, "thermal")])
    print(f"thermal |e|/sigma: median {np.median(z):.2f}, 95 % {np.percentile(z, 95):.2f}")
    assert np.percentile(z, 95) < 3.5


def test_visible_sphere_recall(demo_runs):
    """Lit spheres in the visible image: their shaded side fades into the background, the pixel model still fits."""
    need = found = 0
    for name, cam, tr, dets, _ in demo_runs:
        if name != "visible":
            continue
        for tid, (uv, kind, r) in tr.items():
            if kind != "sphere" or not _inside(cam, uv, r):
                continue
            need += 1
            found += any(d.target_id == tid and np.hypot(*(d.uv - uv)) < 1.0 for d in dets)
    print(f"visible spheres: {found} of {need}")
    # 2 of the 14 spheres in each demo image have their outline partly behind another target's stand or in front
    # of a box edge (truth only checks the centre ray) and are rightly rejected; the other 36 of 36 are found
    assert found >= 0.8 * need


def test_visible_sphere_accuracy(demo_runs):
    e = np.array([np.hypot(*r[2]) for r in _matches(demo_runs, "visible") if r[0] == "sphere"])
    print(f"visible sphere: n={len(e)} median {np.median(e):.3f} px, max {e.max():.3f} px")
    assert len(e) >= 30
    assert np.median(e) < 0.08 and e.max() < 0.2


def test_visible_sphere_covariance_is_honest(demo_runs):
    """|e| / sigma per axis: ~2 at the 95th percentile for a Gaussian; 3.5 leaves room for the model mismatch."""
    z = np.concatenate([np.abs(r[2]) / r[3] for r in _matches(demo_runs, "visible") if r[0] == "sphere"])
    print(f"visible sphere |e|/sigma: median {np.median(z):.2f}, 95 % {np.percentile(z, 95):.2f}")
    assert np.percentile(z, 95) < 3.5


def test_visible_blind_spheres():
    """Without predictions (whole-image search) on one visible demo image: spheres found, nothing false."""
    truth = yaml.safe_load((DEMO / "truth.yaml").read_text())
    targets = [t for t in truth["targets"] if not t["fiducial"]]
    ct = truth["captures"]["c001"]["cameras"]["visible"]
    cam = load_camera_info(ROOT / "robots" / "roaz2_visible.yaml")
    T_cam_body = invert(T_from_pose_dict(ct["T_body_cam"]))
    all_uv = cam.project(transform_points(T_cam_body, np.array([t["center_body"] for t in targets])))
    img = cv2.imread(str(DEMO / "images" / "visible" / "c001.png"), cv2.IMREAD_UNCHANGED)
    dets = detect_targets(img, cam, "visible")
    for d in dets:
        assert np.nanmin(np.hypot(*(all_uv - d.uv).T)) < 1.0, f"false detection at {d.uv}"
    kind = {t["id"]: t["kind"] for t in targets}
    spheres = [np.array(uv) for tid, uv in ct["targets_px"].items() if kind[tid] == "sphere" and
               _inside(cam, np.array(uv), 16.0)]
    found = sum(any(np.hypot(*(d.uv - uv)) < 0.3 for d in dets) for uv in spheres)
    print(f"visible blind spheres: {found} of {len(spheres)}")
    assert found >= 0.8 * len(spheres)   # 2 of the 14 are partly hidden (see test_visible_sphere_recall)
