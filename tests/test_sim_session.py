"""End-to-end simulator consistency: a whole session, read back through the public readers, against its truth.

One small ROAZ II session (coarse scan, few captures) is simulated once per test run and shared.
"""

import filecmp
from dataclasses import replace
import hashlib
import shutil

import cv2
import numpy as np
import pytest
import yaml

from lasercal.cli import main
from lasercal.geometry.pose import T_from_pose_dict, invert, transform_points
from lasercal.model import load_robot, load_session
from lasercal.sim.session import SimOptions, simulate_session

from pathlib import Path

pytestmark = pytest.mark.slow   # a whole session is simulated for the module

REPO = Path(__file__).resolve().parents[1]
ROBOT = str(REPO / "robots" / "roaz2.yaml")
OPTS = SimOptions(seed=3, n_captures=3, scan_step_deg=0.08, write_ply=True)


@pytest.fixture(scope="module")
def session_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "s3"
    simulate_session(load_robot(ROBOT), out, OPTS)
    return out


@pytest.fixture(scope="module")
def truth(session_dir):
    return yaml.safe_load((session_dir / "truth.yaml").read_text())


def test_layout_and_loading(session_dir, truth):
    s = load_session(session_dir)
    assert s.scan_file.name == "scan.e57" and (session_dir / "scan.ply").exists()
    assert len(s.captures) == 3 and not s.missing_images()
    for cap in s.captures:
        assert set(cap.images) == {"thermal", "visible"}
        assert "ptu" in cap.pan_tilt
        th = cv2.imread(str(cap.images["thermal"]), cv2.IMREAD_UNCHANGED)
        vi = cv2.imread(str(cap.images["visible"]), cv2.IMREAD_UNCHANGED)
        assert th.dtype == np.uint16 and th.shape == (240, 320)
        assert vi.dtype == np.uint8 and vi.shape == (958, 1278)
    # the truth is in its own file: the session's keys are those of FORMATS.md only
    assert set(yaml.safe_load((session_dir / "session.yaml").read_text())) == {"schema_version", "robot", "scan",
                                                                                 "captures"}
    assert truth["robot"] == "roaz2" and len(truth["captures"]) == 3


def test_pan_tilt_truth_is_consistent(session_dir, truth):
    """Per-capture true poses equal the true chain at the true angles, and (no encoders) the session reports the
    commanded angles."""
    from lasercal.geometry.pantilt import PanTiltChain

    pt = truth["pan_tilts"]["ptu"]
    chain = PanTiltChain(*(T_from_pose_dict(pt[k]) for k in ("T_body_pan", "T_pan_tilt", "T_tilt_cam")))
    s = load_session(session_dir)
    for cap in s.captures:
        ct = truth["captures"][cap.id]
        true_pan, true_tilt = ct["pan_tilt"]["ptu"]["true_rad"]
        T = T_from_pose_dict(ct["cameras"]["thermal"]["T_body_cam"])
        assert np.abs(chain.T_body_cam(true_pan, true_tilt) - T).max() < 1e-9
        assert cap.pan_tilt["ptu"] == pytest.approx(tuple(ct["pan_tilt"]["ptu"]["commanded_rad"]), abs=1e-9)
        # jitter of 0.3 mrad: the true angle is within 5 sigma of the commanded one
        assert abs(true_pan - cap.pan_tilt["ptu"][0]) < 5 * 0.0003


def _blob_centroid(img, uv, radius_px, noise):
    """Background-subtracted intensity centroid in a window around uv (px), or None when the background ring
    around the blob is not uniform (a blob in front of a wall-floor edge or another target)."""
    u, v = uv
    r = int(np.ceil(radius_px * 2.4)) + 2
    u0, v0 = int(round(u)), int(round(v))
    win = img[v0 - r:v0 + r + 1, u0 - r:u0 + r + 1].astype(float)
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    rho = np.hypot(xx + u0 - u, yy + v0 - v)
    ring = win[(rho > radius_px * 1.7) & (rho < radius_px * 2.4)]
    if ring.std() > 2 * noise:
        return None
    w = np.clip(win - np.median(ring), 0, None)
    w[rho > radius_px * 1.7] = 0
    return np.array([(w * (xx + u0)).sum() / w.sum(), (w * (yy + v0)).sum() / w.sum()])


def test_rendered_targets_land_on_projected_centres(session_dir, truth):
    """Heated spheres in the thermal images: the blob centroid against the projection of the true centre.

    The centroid of a sphere's silhouette is offset from the projected centre by the perspective effect (under
    0.1 px at these sizes), and blur and 50 mK noise add a few hundredths of a pixel: measured median 0.03 px,
    worst under 0.2 px over the captures; the bounds below leave room for the thermal noise on the smallest blobs.
    """
    robot = load_robot(ROBOT)
    K = robot.cameras["thermal"].intrinsics
    targets = {t["id"]: t for t in truth["targets"]}
    s = load_session(session_dir)
    offsets = []
    for cap in s.captures:
        img = cv2.imread(str(cap.images["thermal"]), cv2.IMREAD_UNCHANGED)
        T_body_cam = T_from_pose_dict(truth["captures"][cap.id]["cameras"]["thermal"]["T_body_cam"])
        for tid, uv in truth["captures"][cap.id]["cameras"]["thermal"]["targets_px"].items():
            t = targets[tid]
            if t["kind"] != "sphere":
                continue
            p_cam = transform_points(invert(T_body_cam), np.array([t["center_body"]]))[0]
            radius_px = K.fx * t["size_m"] / 2 / p_cam[2]
            if not (8 < uv[0] - 2.5 * radius_px and uv[0] + 2.5 * radius_px < K.width - 8 and
                    8 < uv[1] - 2.5 * radius_px and uv[1] + 2.5 * radius_px < K.height - 8):
                continue
            c = _blob_centroid(img, uv, radius_px, noise=100 * OPTS.thermal_netd_k)
            if c is None:
                continue
            offsets.append(np.hypot(*(c - uv)))
    offsets = np.array(offsets)
    assert len(offsets) >= 4
    print(f"thermal sphere blob centroid vs projected centre: median {np.median(offsets):.3f} px, "
          f"max {offsets.max():.3f} px over {len(offsets)} blobs")
    assert np.median(offsets) < 0.15
    assert offsets.max() < 0.4


def test_scan_points_lie_on_true_target_surfaces(session_dir, truth):
    """Points read back from the E57 (file frame, float64), mapped to the body with the true T_body_scan, lie on
    the true sphere surfaces: residual std within 25 % of the 2 mm range noise (grazing rays are noisier), mean
    within 0.5 mm."""
    from lasercal.scan.read import read_scan

    scan = read_scan(session_dir / "scan.e57")
    T_body_scan = T_from_pose_dict(truth["T_body_scan"])
    p_body = transform_points(T_body_scan, scan.points)
    res_all = []
    for t in truth["targets"]:
        if t["kind"] != "sphere":
            continue
        c, r = np.array(t["center_body"]), t["size_m"] / 2
        d = np.linalg.norm(p_body - c, axis=1)
        sel = np.abs(d - r) < 0.012
        if sel.sum() < 20:
            continue
        res_all.append(d[sel] - r)
    res = np.concatenate(res_all)
    assert len(res_all) >= 8
    print(f"sphere surface residuals: std {res.std() * 1e3:.2f} mm, mean {res.mean() * 1e3:.3f} mm, "
          f"{len(res)} points on {len(res_all)} spheres")
    assert 0.0017 < res.std() < 0.0025
    assert abs(res.mean()) < 0.0005


def test_e57_pose_round_trip_in_float64(session_dir, truth):
    """The E57 scan pose read back by name with pye57 equals the truth in float64 at UTM scale."""
    import pye57

    e57 = pye57.E57(str(session_dir / "scan.e57"))
    header = e57.get_header(0)
    node = header.node["pose"]
    q_wxyz = [node["rotation"][k].value() for k in "wxyz"]
    t = np.array([node["translation"][k].value() for k in "xyz"])
    T_true = T_from_pose_dict(truth["scans"][0]["T_file_scan"])
    assert abs(t[0]) > 1e5  # georeferenced
    assert np.abs(t - T_true[:3, 3]).max() < 1e-9
    from lasercal.geometry.pose import T_from_xyz_quat, quat_xyzw_from_wxyz

    assert np.abs(T_from_xyz_quat(t, quat_xyzw_from_wxyz(q_wxyz))[:3, :3] - T_true[:3, :3]).max() < 1e-12
    # T_body_scan of the truth maps the file frame: T_body_scanner == T_body_scan @ T_file_scanner
    T_body_scanner = T_from_pose_dict(truth["scans"][0]["T_body_scanner"])
    assert np.abs(T_from_pose_dict(truth["T_body_scan"]) @ T_true - T_body_scanner).max() < 1e-6


def test_streams_have_nuc_gaps(session_dir, truth):
    import csv

    rows = list(csv.DictReader(open(session_dir / "streams" / "thermal.csv")))
    stamps = np.array([float(r["stamp"]) for r in rows])
    gaps = np.diff(stamps)
    assert np.median(gaps) == pytest.approx(1 / 9, rel=0.05)
    assert all(1.5 <= b - a <= 2.0 for a, b in truth["streams"]["nuc_gaps_s"])
    inside = [(a, b) for a, b in truth["streams"]["nuc_gaps_s"] if b < stamps[-1]]
    assert (gaps > 1.4).sum() == len(inside) >= 1


def _robot_with_a_small_visible_camera(folder: Path) -> str:
    """ROAZ II with its visible camera at a quarter of the resolution (same field of view and lens): what the
    determinism test compares does not depend on the resolution, and the 1278x958 image is most of a tiny session's
    rendering time (64 of 71 s)."""
    folder.mkdir()
    for f in (REPO / "robots").glob("roaz2*.yaml"):
        shutil.copy2(f, folder / f.name)
    cam = yaml.safe_load((folder / "roaz2_visible.yaml").read_text())
    cam["image_width"], cam["image_height"] = 320, 240
    for key in ("camera_matrix", "projection_matrix"):
        data = cam[key]["data"]
        cam[key]["data"] = [v * 0.25 if i in (0, 2, 4, 5) or (key == "projection_matrix" and i == 6) else v
                            for i, v in enumerate(data)]
    (folder / "roaz2_visible.yaml").write_text(yaml.safe_dump(cam, sort_keys=False))
    return str(folder / "roaz2.yaml")


def test_deterministic_for_a_seed(tmp_path):
    """Same seed, same options: the same images, streams, truth and scan points (a small session, twice)."""
    tiny = SimOptions(seed=11, n_captures=2, scan_step_deg=0.3, write_ply=True)
    robot_file = _robot_with_a_small_visible_camera(tmp_path / "robot")
    a_dir, b_dir = tmp_path / "a", tmp_path / "b"
    for out in (a_dir, b_dir):
        simulate_session(load_robot(robot_file), out, tiny)
    for rel in ["images/thermal/c001.png", "images/thermal/c002.png", "images/visible/c002.png",
                "streams/thermal.csv", "streams/visible.csv", "session.yaml"]:
        assert filecmp.cmp(a_dir / rel, b_dir / rel, shallow=False), rel
    a = yaml.safe_load((a_dir / "truth.yaml").read_text())
    b = yaml.safe_load((b_dir / "truth.yaml").read_text())
    assert a == b
    h = [hashlib.sha256((d / "scan.ply").read_bytes()).hexdigest() for d in (a_dir, b_dir)]
    assert h[0] == h[1]
    # and a different seed gives a different session
    simulate_session(load_robot(robot_file), tmp_path / "c", replace(tiny, seed=12))
    assert not filecmp.cmp(a_dir / "images/thermal/c001.png", tmp_path / "c/images/thermal/c001.png",
                           shallow=False)
    # the survey error has its own stream: without it, only the fiducials move (onto the robot file's coordinates)
    simulate_session(load_robot(robot_file), tmp_path / "d", replace(tiny, fiducial_survey=False))
    d = yaml.safe_load((tmp_path / "d" / "truth.yaml").read_text())
    for key in ("T_body_scan", "cameras", "pan_tilts", "captures"):
        assert d[key] == a[key], key
    assert [t for t in d["targets"] if not t["fiducial"]] == [t for t in a["targets"] if not t["fiducial"]]
    file_xyz = {f.id: list(f.xyz_m) for f in load_robot(robot_file).fiducials}
    assert {t["id"]: t["center_body"] for t in d["targets"] if t["fiducial"]} == file_xyz
    assert all(v["error_m"] == [0.0, 0.0, 0.0] for v in d["fiducial_survey"].values())


def test_fiducials_carry_the_robot_files_survey_error(truth):
    """The true fiducials are the robot file's coordinates plus N(0, sigma_m^2) per axis, recorded in truth.yaml."""
    robot = load_robot(ROBOT)
    survey = truth["fiducial_survey"]
    centres = {t["id"]: np.array(t["center_body"]) for t in truth["targets"] if t["fiducial"]}
    assert set(survey) == set(centres) == {f.id for f in robot.fiducials}
    z = []
    for f in robot.fiducials:
        s = survey[f.id]
        assert s["sigma_m"] == f.sigma_m == 0.001
        np.testing.assert_allclose(s["file_xyz_m"], f.xyz_m, atol=0)
        np.testing.assert_allclose(s["true_xyz_m"], centres[f.id], atol=0)
        np.testing.assert_allclose(np.array(s["file_xyz_m"]) - s["true_xyz_m"], s["error_m"], atol=1e-15)
        z.extend(np.array(s["error_m"]) / f.sigma_m)
    # 18 standard normal draws: none beyond 4.5, RMS within [0.4, 1.7] (chi2 with 18 dof, 0.1 % tails)
    assert np.max(np.abs(z)) < 4.5 and 0.4 < np.sqrt(np.mean(np.square(z))) < 1.7, z


def test_existing_session_is_never_overwritten(session_dir, capsys):
    before = (session_dir / "session.yaml").read_bytes()
    rc = main(["simulate", "--robot", ROBOT, "--out", str(session_dir), "--captures", "1", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("error: ") and str(session_dir) in err and "--out" in err
    assert (session_dir / "session.yaml").read_bytes() == before


def test_validate_command(session_dir, capsys):
    assert main(["validate", str(session_dir)]) == 0
    out = capsys.readouterr().out
    assert "3 captures" in out and "6 images ok" in out


def test_bundled_demo_session_validates(capsys):
    """The demo session under scans/ is complete: every image there and readable, the scan loads."""
    demo = REPO / "scans" / "roaz2_demo"
    assert main(["validate", str(demo)]) == 0
    out = capsys.readouterr().out
    n = yaml.safe_load((demo / "truth.yaml").read_text())["scans"][0]["valid_points"]
    assert "8 captures" in out and "11 images ok" in out and f"{n:,} valid points" in out
