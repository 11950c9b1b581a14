"""The scan side of a session, end to end: detect (or take picked points), find the fiducials, register.

Runs on the bundled demo session (a 0.1 deg scan, 2 mm range noise, georeferenced) against its truth.
"""

from pathlib import Path

import numpy as np
import pytest
import yaml

from lasercal.errors import InputError
from lasercal.geometry.pose import T_from_pose_dict, deviation, invert, transform_points
from lasercal.model import load_session
from lasercal.pipeline.scan_side import register_session

DEMO = Path(__file__).resolve().parents[1] / "scans" / "roaz2_demo"


@pytest.fixture(scope="module")
def truth():
    return yaml.safe_load((DEMO / "truth.yaml").read_text())


@pytest.fixture(scope="module")
def side():
    return register_session(load_session(DEMO))


def registration_error(T_body_scan, T_true, points_body):
    """Worst displacement (m) of ``points_body`` mapped through the estimate instead of the truth, and the
    rotation error (rad). At UTM scale the translation of T_body_scan itself is kilometres of lever arm, so the
    translation error is measured where it matters: at the robot and the targets."""
    moved = transform_points(T_body_scan, transform_points(invert(T_true), points_body))
    return np.abs(moved - points_body).max(), np.abs(deviation(T_body_scan, T_true)[3:]).max()


@pytest.mark.slow
def test_demo_registration_against_truth(side, truth):
    """All six fiducials found by their distance pattern; the registration error is within 4 reported sigma per
    axis (at the fiducials' centroid, where its covariance is well conditioned), and small in absolute terms: at
    this 0.1 deg demo resolution the sigma is about 0.4 mm and 0.25-0.6 mrad, so within 3 mm over a 12 m site."""
    reg = side.registration
    assert sorted(reg.matches) == ["F1", "F2", "F3", "F4", "F5", "F6"]
    assert reg.rms_m < 0.0015
    T_true = T_from_pose_dict(truth["T_body_scan"])
    c = reg.centroid_body
    # deviation of the estimate from the truth, with the translation taken at the centroid
    moved = transform_points(reg.T_body_scan, transform_points(invert(T_true), c[None]))[0]
    dev = np.concatenate([moved - c, deviation(reg.T_body_scan, T_true)[3:]])
    z = dev / reg.sigma_at_fiducials
    pts = np.array([t["center_body"] for t in truth["targets"]])
    err_m, err_rad = registration_error(reg.T_body_scan, T_true, pts)
    print(f"T_body_scan error: {err_m * 1e3:.2f} mm over the site, {err_rad * 1e3:.3f} mrad; "
          f"normalised {np.round(z, 2)}")
    assert np.abs(z).max() < 4
    assert err_m < 0.003 and err_rad < 0.001


@pytest.mark.slow
def test_demo_scene_targets_in_body_frame(side, truth):
    """Scene targets mapped into the body frame land on the true centres of targets of their kind: spheres within
    2.5 mm (detection noise of 30-70-point spheres plus the registration's lever arm at 10 m); flat targets, whose
    centre a 0.1 deg scan (18-22 mm spacing) places only to about a point spacing, within 4 of their reported
    sigma plus that registration allowance."""
    true = [(t["kind"], np.array(t["center_body"])) for t in truth["targets"] if not t["fiducial"]]
    errs = {}
    for k, p in zip(side.scene, side.scene_body):
        target = side.targets[k]
        d = min(np.linalg.norm(q - p) for kind, q in true if kind == target.kind)
        bound = 0.0025 if target.kind == "sphere" else 4 * target.sigma_m.max() + 0.0025
        assert d < bound, f"{target.id} ({target.kind}) is {d * 1e3:.1f} mm from the nearest true {target.kind}"
        errs.setdefault(target.kind, []).append(d)
    assert len(errs.get("sphere", [])) >= 12
    for kind, e in errs.items():
        print(f"{kind}: {len(e)}, median {np.median(e) * 1e3:.2f} mm, max {max(e) * 1e3:.2f} mm")


def write_picks(path, truth, rng, sigma_m=0.002, style="label"):
    """A CloudCompare point-list export of the targets in the scan frame, picked with ``sigma_m`` noise."""
    lines = []
    for k, t in enumerate(truth["targets"]):
        p = np.array(t["center_scan"]) + rng.normal(scale=sigma_m, size=3)
        if style == "label":
            lines.append(f"Point #{k},{p[0]:.12f},{p[1]:.12f},{p[2]:.12f}")
        else:
            lines.append(f"{p[0]:.6f},{p[1]:.6f},{p[2]:.6f}")
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("style", ["label", "xyz"])
def test_picked_points_session(tmp_path, truth, style):
    """{kind: picked} in a session: the picked points replace detection; registration still finds the fiducials
    among them (picking noise 2 mm: T_body_scan within 4 mm over the site, 0.8 mrad)."""
    import shutil

    session = tmp_path / "s"
    shutil.copytree(DEMO, session)
    write_picks(session / "picks.txt", truth, np.random.default_rng(1), style=style)
    text = (session / "session.yaml").read_text()
    data = yaml.safe_load(text)
    data["robot"] = str((DEMO / data["robot"]).resolve())
    data["scan"]["targets"] = {"kind": "picked", "file": "picks.txt"}
    (session / "session.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    side = register_session(load_session(session))
    assert len(side.registration.matches) == 6 and len(side.scene) == 21
    pts = np.array([t["center_body"] for t in truth["targets"]])
    err_m, err_rad = registration_error(side.registration.T_body_scan, T_from_pose_dict(truth["T_body_scan"]), pts)
    assert err_m < 0.004 and err_rad < 0.0008


def test_too_few_picks_refused(tmp_path):
    import shutil

    session = tmp_path / "s"
    shutil.copytree(DEMO, session)
    (session / "picks.txt").write_text("1.0,2.0,3.0\n4.0,5.0,6.0\n")
    data = yaml.safe_load((session / "session.yaml").read_text())
    data["robot"] = str((DEMO / data["robot"]).resolve())
    data["scan"]["targets"] = {"kind": "picked", "file": "picks.txt"}
    (session / "session.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    with pytest.raises(InputError, match="picks.txt.*2 picked points"):
        register_session(load_session(session))
