"""Registration of scan targets to the body frame (lasercal.scan.register, lasercal register).

Synthetic truth: a random, non-identity T_scan_body at UTM scale (translation ~ (5e5, 4.6e6, 10) m), the robot's
fiducials among ~20 random scene targets within 20 m, sphere-centre noise 0.7 mm per axis (anisotropic along the
scanner's line of sight where stated) and CAD noise 0.5 mm. Tolerances are derived from the noise: every
per-axis error within 4 predicted sigma, and the predicted sigma honest to 20 % over 200 trials. For scale, with
6 fiducials spread over 4 m the predicted sigma at the fiducials is ~0.3 mm and ~0.2-0.4 mrad; with 3, ~0.4 mm and
up to ~1.6 mrad; the absolute bounds below (5 mm, 10 mrad) are only a backstop.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from lasercal.cli import main
from lasercal.errors import DegenerateError
from lasercal.geometry.pose import T_from_R_t, deviation, invert, transform_points
from lasercal.scan.register import fit_rigid, match_fiducials, register_scan

ROBOT = Path(__file__).resolve().parents[1] / "robots" / "roaz2.yaml"
ROAZ2 = np.array([[1.850, 0.980, 0.420], [-1.720, 1.030, 0.450], [0.410, 0.120, 2.180],
                  [-0.520, 0.930, 1.150], [2.080, 0.210, 0.640], [-1.950, 0.350, 0.980]])
IDS = [f"F{i + 1}" for i in range(6)]
SIGMA_SCAN_M = 0.0007
SIGMA_BODY_M = 0.0005


def utm_pose(rng) -> np.ndarray:
    """A random T_scan_body: any rotation, the robot at UTM-like coordinates."""
    R = Rotation.random(random_state=rng).as_matrix()
    return T_from_R_t(R, np.array([5e5, 4.6e6, 10.0]) + rng.normal(0, 100, 3))


def scene_body(rng, fiducials_body, n_extra) -> np.ndarray:
    """(n_extra, 3) scene targets in the body frame, 0.3 m or more from any fiducial."""
    out = []
    while len(out) < n_extra:
        p = rng.uniform([-20, -20, -1], [20, 20, 5])
        if np.min(np.linalg.norm(fiducials_body - p, axis=1)) > 0.3:
            out.append(p)
    return np.array(out)


def line_of_sight_cov(rng, points_scan, scanner_scan, sigma_range=0.0010, sigma_cross=0.0005) -> np.ndarray:
    """(N, 3, 3) sphere-centre covariances: larger along the scanner's line of sight, as for a real TLS."""
    d = points_scan - scanner_scan
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return (sigma_cross ** 2 * np.eye(3) + (sigma_range ** 2 - sigma_cross ** 2) * d[:, :, None] * d[:, None, :])


def make_scan(rng, fiducials_body, visible, n_extra=20, T_scan_body=None, anisotropic=False):
    """Noisy scan targets (shuffled). Returns points_scan, cov_scan, T_body_scan_true, {fiducial idx: scan idx}."""
    T_scan_body = utm_pose(rng) if T_scan_body is None else T_scan_body
    body = np.vstack([fiducials_body[visible], scene_body(rng, fiducials_body, n_extra)])
    points = transform_points(T_scan_body, body)
    if anisotropic:
        cov = line_of_sight_cov(rng, points, transform_points(T_scan_body, np.array([[6.0, -4.0, 1.5]]))[0])
    else:
        cov = np.broadcast_to(np.eye(3) * SIGMA_SCAN_M ** 2, (len(points), 3, 3)).copy()
    noise = np.einsum("kij,kj->ki", np.linalg.cholesky(cov), rng.standard_normal(points.shape))
    order = rng.permutation(len(points))
    truth = {int(f): int(np.flatnonzero(order == k)[0]) for k, f in enumerate(visible)}
    return (points + noise)[order], cov[order], invert(T_scan_body), truth


def cad(rng, fiducials_body):
    """The robot file's fiducials: the true ones plus CAD / total-station noise."""
    return [(IDS[i] if i < len(IDS) else f"F{i + 1}", p + rng.normal(0, SIGMA_BODY_M, 3))
            for i, p in enumerate(fiducials_body)]


def centroid_error(reg, T_body_scan_true) -> np.ndarray:
    """(6,) error with the translation at the fiducials' centroid (m, rad): comparable to sigma_at_fiducials."""
    c = reg.fit.centroid_body
    p_scan = transform_points(invert(T_body_scan_true), c[None])
    e_t = transform_points(reg.T_body_scan, p_scan)[0] - c
    e_r = Rotation.from_matrix(reg.T_body_scan[:3, :3] @ T_body_scan_true[:3, :3].T).as_rotvec()
    return np.concatenate([e_t, e_r])


# --- accuracy over random poses ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("n_visible", [3, 4, 6])
def test_recovers_T_body_scan_over_random_utm_poses(n_visible):
    rng = np.random.default_rng(100 + n_visible)
    chi2 = []
    for _ in range(40):
        visible = np.sort(rng.choice(6, n_visible, replace=False))
        pts, cov, T_true, truth = make_scan(rng, ROAZ2, visible, anisotropic=bool(rng.integers(2)))
        reg = register_scan(pts, cov, cad(rng, ROAZ2), sigma_body_m=SIGMA_BODY_M)
        assert reg.matches == {IDS[f]: s for f, s in truth.items()}
        assert sorted(reg.unmatched_fiducials) == sorted(IDS[i] for i in range(6) if i not in visible)
        dev = deviation(reg.T_body_scan, T_true)          # FORMATS.md axes: translation of the scan origin
        assert np.all(np.abs(dev / reg.sigma) < 4.0), dev / reg.sigma
        err = centroid_error(reg, T_true)                  # translation at the fiducials
        assert np.all(np.abs(err / reg.sigma_at_fiducials) < 4.0), err / reg.sigma_at_fiducials
        assert np.linalg.norm(err[:3]) < 0.005 and np.linalg.norm(err[3:]) < 0.010
        # Mahalanobis norm at the fiducials: at UTM scale the scan-origin translation's second-order lever-arm
        # term (metres) swamps the thin direction of reg.cov, so that one is checked per axis only (above).
        chi2.append(err @ np.linalg.solve(reg.cov_at_fiducials, err))
        assert ("only 3 fiducials matched" in " ".join(reg.warnings)) == (n_visible == 3)
    # Mahalanobis error of a 6-dof estimate: mean 6 (std of the mean over 40 trials ~0.55).
    assert 4.3 < np.mean(chi2) < 7.7, np.mean(chi2)


@pytest.mark.slow
def test_covariance_is_honest_over_200_trials():
    """Fixed geometry, fresh noise: empirical std per axis within 20 % of the predicted sigma (std-of-std ~5 %)."""
    rng = np.random.default_rng(7)
    T_scan_body = utm_pose(rng)
    scene = scene_body(rng, ROAZ2, 20)
    body = np.vstack([ROAZ2, scene])
    points = transform_points(T_scan_body, body)
    cov = line_of_sight_cov(rng, points, transform_points(T_scan_body, np.array([[6.0, -4.0, 1.5]]))[0])
    L = np.linalg.cholesky(cov)
    T_true = invert(T_scan_body)
    devs, errs, sigmas, sigmas_c = [], [], [], []
    for _ in range(200):
        pts = points + np.einsum("kij,kj->ki", L, rng.standard_normal(points.shape))
        reg = register_scan(pts, cov, cad(rng, ROAZ2), sigma_body_m=SIGMA_BODY_M)
        devs.append(deviation(reg.T_body_scan, T_true))
        errs.append(centroid_error(reg, T_true))
        sigmas.append(reg.sigma)
        sigmas_c.append(reg.sigma_at_fiducials)
    ratio = np.std(devs, axis=0) / np.mean(sigmas, axis=0)
    ratio_c = np.std(errs, axis=0) / np.mean(sigmas_c, axis=0)
    assert np.all(np.abs(ratio - 1) < 0.2), ratio
    assert np.all(np.abs(ratio_c - 1) < 0.2), ratio_c
    assert np.all(np.abs(np.mean(errs, axis=0)) < 4 * np.mean(sigmas_c, axis=0) / np.sqrt(200))  # unbiased


def test_fit_rigid_full_covariance_matches_monte_carlo_without_matching():
    rng = np.random.default_rng(11)
    T_scan_body = utm_pose(rng)
    points = transform_points(T_scan_body, ROAZ2[:4])
    cov = line_of_sight_cov(rng, points, points.mean(axis=0) + [8.0, 3.0, 1.0], 0.002, 0.0004)
    L = np.linalg.cholesky(cov)
    errs, sig = [], None
    for _ in range(200):
        fit = fit_rigid(points + np.einsum("kij,kj->ki", L, rng.standard_normal(points.shape)),
                        ROAZ2[:4] + rng.normal(0, SIGMA_BODY_M, (4, 3)), cov, sigma_body_m=SIGMA_BODY_M)
        errs.append(deviation(fit.T_body_scan, invert(T_scan_body)))
        sig = fit.sigma
        assert fit.dof == 6 and fit.rms_m < 0.005
    ratio = np.std(errs, axis=0) / sig
    assert np.all(np.abs(ratio - 1) < 0.2), ratio


# --- matching ---------------------------------------------------------------------------------------------------------

def test_matching_40_targets_and_8_fiducials():
    """The case tools/bench_speed.py times (against an exhaustive triple search)."""
    rng = np.random.default_rng(3)
    fiducials = np.vstack([ROAZ2, [[0.9, -0.95, 0.55], [-1.1, -1.02, 1.45]]])
    pts, _, T_true, truth = make_scan(rng, fiducials, np.arange(8), n_extra=32)
    assert len(pts) == 40
    match = match_fiducials(pts, fiducials)
    assert match.matches == truth
    assert np.linalg.norm(deviation(match.T_body_scan, T_true)[3:]) < 0.005


def test_matching_tolerates_scene_targets_near_fiducial_distances():
    """Scene targets forming a copy of two fiducials' distance do not mislead the match."""
    rng = np.random.default_rng(5)
    T_scan_body = utm_pose(rng)
    decoy = ROAZ2[[0, 1]] + [6.0, -3.0, 0.0]                 # same F1-F2 distance, elsewhere
    body = np.vstack([ROAZ2, decoy, scene_body(rng, ROAZ2, 18)])
    pts = transform_points(T_scan_body, body) + rng.normal(0, SIGMA_SCAN_M, body.shape)
    match = match_fiducials(pts, ROAZ2)
    assert match.matches == {i: i for i in range(6)}


def _rectangle():
    return np.array([[1.0, 0.5, 0.8], [-1.0, 0.5, 0.8], [-1.0, -0.5, 0.8], [1.0, -0.5, 0.8]])


def _square():
    return np.array([[0.8, 0.8, 1.0], [-0.8, 0.8, 1.0], [-0.8, -0.8, 1.0], [0.8, -0.8, 1.0]])


@pytest.mark.parametrize("layout", [_rectangle(), _square()], ids=["rectangle", "square"])
def test_symmetric_layout_is_refused_naming_a_fiducial(layout):
    rng = np.random.default_rng(21)
    ids = ["FL", "RL", "RR", "FR"]
    pts, cov, _, _ = make_scan(rng, layout, np.arange(4))
    with pytest.raises(DegenerateError) as exc:
        register_scan(pts, cov, list(zip(ids, layout)))
    msg = str(exc.value)
    assert "symmetric" in msg
    m = re.search(r"move fiducial (\w+) by about (\d+) mm \(e\.g\. along body \[([-\d., ]+)\]\)", msg)
    assert m and m.group(1) in ids, msg
    # Doing what the message says breaks the symmetry: the registration is then unique and right.
    moved = layout.copy()
    k = ids.index(m.group(1))
    moved[k] += float(m.group(2)) * 1e-3 * np.array([float(v) for v in m.group(3).split(",")])
    pts, cov, T_true, truth = make_scan(rng, moved, np.arange(4))
    reg = register_scan(pts, cov, list(zip(ids, moved)))
    assert reg.matches == {ids[f]: s for f, s in truth.items()}
    assert np.all(np.abs(deviation(reg.T_body_scan, T_true) / reg.sigma) < 4)


def test_isosceles_triangle_is_refused_naming_a_fiducial():
    rng = np.random.default_rng(22)
    tri = np.array([[1.5, 0.0, 0.5], [-0.5, 0.8, 0.6], [-0.5, -0.8, 0.6]])    # F2, F3 mirror about the x-z plane
    pts, cov, _, _ = make_scan(rng, tri, np.arange(3))
    with pytest.raises(DegenerateError) as exc:
        register_scan(pts, cov, list(zip(["F1", "F2", "F3"], tri)))
    msg = str(exc.value)
    assert "symmetric" in msg and "F2<->F3" in msg
    assert re.search(r"move fiducial F[123] by about \d+ mm", msg), msg


def test_symmetric_visible_subset_is_refused_and_asks_for_the_hidden_fiducial():
    rng = np.random.default_rng(23)
    layout = np.array([[1.5, 0.0, 0.5], [-0.5, 0.8, 0.6], [-0.5, -0.8, 0.6], [0.3, 0.4, 1.9]])
    ids = ["F1", "F2", "F3", "F4"]
    pts, cov, T_true, truth = make_scan(rng, layout, np.arange(4))   # all four: the asymmetric F4 decides
    reg = register_scan(pts, cov, list(zip(ids, layout)))
    assert reg.matches == {ids[f]: s for f, s in truth.items()}
    pts, cov, _, _ = make_scan(rng, layout, np.arange(3))             # F4 hidden: ambiguous
    with pytest.raises(DegenerateError, match=r"make F4 visible"):
        register_scan(pts, cov, list(zip(ids, layout)))


def test_collinear_fiducials_are_refused():
    rng = np.random.default_rng(24)
    line = np.array([[1.0, 0.2, 0.5], [0.0, 0.2, 0.5], [-1.5, 0.2, 0.5], [-2.0, 0.2, 0.5]])
    pts, cov, _, _ = make_scan(rng, line, np.arange(4))
    with pytest.raises(DegenerateError, match=r"collinear.*add a fiducial off the line through F1-F4"):
        register_scan(pts, cov, list(zip(["F1", "F2", "F3", "F4"], line)))
    with pytest.raises(DegenerateError, match=r"add a fiducial off the line through F1-F3"):
        fit_rigid(line[:3] + 1e5, line[:3], ids=["F1", "F2", "F3"])


def test_fewer_than_three_are_refused():
    rng = np.random.default_rng(25)
    with pytest.raises(DegenerateError, match="3"):
        register_scan(rng.normal(size=(10, 3)), None, [("F1", [0, 0, 0]), ("F2", [1, 0, 0])])
    pts, cov, _, _ = make_scan(rng, ROAZ2, np.array([0, 2]))          # two of six visible
    with pytest.raises(DegenerateError, match="no three"):
        register_scan(pts, cov, list(zip(IDS, ROAZ2)))
    with pytest.raises(DegenerateError, match="at least 3"):
        fit_rigid(ROAZ2[:2], ROAZ2[:2])


def test_moved_fiducial_is_reported():
    rng = np.random.default_rng(26)
    true_layout = ROAZ2.copy()
    true_layout[3] += [0.03, 0.0, 0.0]                                # F4 moved 30 mm since the survey
    pts, cov, _, _ = make_scan(rng, true_layout, np.arange(6))
    reg = register_scan(pts, cov, list(zip(IDS, ROAZ2)))
    assert reg.unmatched_fiducials == ["F4"]
    assert any("F4 not matched" in w for w in reg.warnings), reg.warnings


# --- command line -----------------------------------------------------------------------------------------------------

def write_targets_csv(path, pts, cov, ids=None):
    ids = ids or [f"T{k:02d}" for k in range(len(pts))]
    sig = np.sqrt(np.einsum("kii->ki", cov))
    rows = [f"{i},{p[0]:.6f},{p[1]:.6f},{p[2]:.6f},{s[0]:.6g},{s[1]:.6g},{s[2]:.6g}" for i, p, s in zip(ids, pts, sig)]
    path.write_text("id,x,y,z,sx,sy,sz\n" + "\n".join(rows) + "\n")
    return ids


def test_cli_writes_registration_yaml_and_json(tmp_path, capsys):
    rng = np.random.default_rng(31)
    visible = np.array([0, 1, 2, 3, 5])
    pts, cov, T_true, truth = make_scan(rng, ROAZ2, visible)
    csv = tmp_path / "targets.csv"
    tids = write_targets_csv(csv, pts, cov)
    out = tmp_path / "registration.yaml"
    assert main(["register", str(csv), "--robot", str(ROBOT), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert re.search(r"matched 5 of 6 fiducials .*RMS \d+\.\d mm, worst F\d \d+\.\d mm", printed), printed
    doc = yaml.safe_load(out.read_text())
    assert out.read_text().startswith("# lasercal registration")
    assert list(doc)[:2] == ["schema_version", "generated"] and doc["schema_version"] == 1
    assert doc["matches"] == {IDS[f]: tids[s] for f, s in truth.items()}
    assert doc["unmatched_fiducials"] == ["F5"]
    assert set(doc["sigma"]) == {"x_m", "y_m", "z_m", "roll_rad", "pitch_rad", "yaw_rad"}
    from lasercal.geometry.pose import T_from_xyz_quat
    T = T_from_xyz_quat(doc["T_body_scan"]["xyz_m"], doc["T_body_scan"]["quat_xyzw"])
    dev = deviation(T, T_true)
    sigma = np.array([doc["sigma"][k] for k in ("x_m", "y_m", "z_m", "roll_rad", "pitch_rad", "yaw_rad")])
    assert np.all(np.abs(dev / sigma) < 4)
    assert doc["rms_m"] < 0.003 and set(doc["residuals_m"]) == {IDS[f] for f in visible}

    assert main(["register", str(csv), "--robot", str(ROBOT), "--json"]) == 0
    j = json.loads(capsys.readouterr().out)
    assert j["matches"] == doc["matches"] and j["T_body_scan"]["xyz_m"] == pytest.approx(doc["T_body_scan"]["xyz_m"])


@pytest.mark.parametrize("content, expected", [
    ("id,x,y,z,sx\nT1,1,2,3,0.001\nT2,2,3,4,0.001\nT3,5,5,5,0.001\n", r"line 1: .*lacks column\(s\) sy, sz"),
    ("", r"no header line id,x,y,z,sx,sy,sz \(the file is empty\)"),
    ("Point #1,1,2,3\nPoint #2,2,3\n", r"line 2: coordinates .* are not numbers"),
    ("1.0 2.0 3.0\n2.0 3.0 4.0\n", r"has 2 target\(s\); at least 3"),
    ("id,x,y,z,sx,sy,sz\nT1,1,2,3,0.001,0.001,0.001\nT2,2,abc,4,0.001,0.001,0.001\nT3,5,5,5,0.001,0.001,0.001\n",
     r"line 3: column 'y' is 'abc', not a number"),
    ("id,x,y,z,sx,sy,sz\nT1,1,2,3,0.001,0.001,0.001\nT2,2,3,4,0.001,0.001,0.001\n", r"has 2 target\(s\); at least 3"),
    ("id,x,y,z,sx,sy,sz\nT1,1,2,3,0.001,0.001,0.001\nT1,2,3,4,0.001,0.001,0.001\nT3,5,5,5,0.001,0.001,0.001\n",
     r"line 3: id 'T1' already used on line 2"),
    ("id,x,y,z,sx,sy,sz\nT1,1,2,3,0.001,0.001\n", r"line 2: 6 value\(s\) but the header has 7"),
])
def test_cli_bad_csv_names_file_line_and_fix(tmp_path, capsys, content, expected):
    csv = tmp_path / "bad.csv"
    csv.write_text(content)
    assert main(["register", str(csv), "--robot", str(ROBOT)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and str(csv) in err and ";" in err and len(err.splitlines()) == 1
    assert re.search(expected, err), err


@pytest.mark.parametrize("form", ["label", "index", "plain", "csv"])
def test_cli_reads_cloudcompare_point_lists(tmp_path, capsys, form):
    """A CloudCompare point list (or a CSV id,x,y,z) registers like the scan-targets CSV, with --pick-sigma-m."""
    rng = np.random.default_rng(33)
    pts, cov, T_true, truth = make_scan(rng, ROAZ2, np.arange(6))
    lines = {"label": [f"Point #{k + 1},{p[0]:.12f},{p[1]:.12f},{p[2]:.12f}" for k, p in enumerate(pts)],
             "index": [f"{k},{p[0]:.12f},{p[1]:.12f},{p[2]:.12f}" for k, p in enumerate(pts)],
             "plain": [f"{p[0]:.12f} {p[1]:.12f} {p[2]:.12f}" for p in pts],
             "csv": ["id,x,y,z"] + [f"T{k:02d},{p[0]:.12f},{p[1]:.12f},{p[2]:.12f}" for k, p in enumerate(pts)]}[form]
    picks = tmp_path / "picks.txt"
    picks.write_text("\n".join(lines) + "\n")
    assert main(["register", str(picks), "--robot", str(ROBOT), "--json", "--pick-sigma-m", "0.001"]) == 0
    doc = json.loads(capsys.readouterr().out)
    ids = {"label": [f"Point #{k + 1}" for k in range(len(pts))], "index": [str(k) for k in range(len(pts))],
           "plain": [f"P{k + 1}" for k in range(len(pts))], "csv": [f"T{k:02d}" for k in range(len(pts))]}[form]
    assert doc["matches"] == {IDS[f]: ids[s] for f, s in truth.items()}
    from lasercal.geometry.pose import T_from_xyz_quat
    T = T_from_xyz_quat(doc["T_body_scan"]["xyz_m"], doc["T_body_scan"]["quat_xyzw"])
    sigma = np.array([doc["sigma_at_fiducials"][k] for k in ("x_m", "y_m", "z_m", "roll_rad", "pitch_rad", "yaw_rad")])
    assert np.all(sigma[:3] > 0.0003)      # the 1 mm pick sigma, not the scan's 0.7 mm fits, sets the uncertainty
    assert np.linalg.norm(deviation(T, T_true)[3:]) < 0.005
    assert main(["register", str(picks), "--robot", str(ROBOT), "--pick-sigma-m", "0"]) == 2
    assert "--pick-sigma-m 0.0 must be positive" in capsys.readouterr().err


def test_cli_symmetric_scan_exits_2(tmp_path, capsys):
    """A scan that sees only an isosceles subset would be refused; here: the targets do not contain the robot."""
    rng = np.random.default_rng(32)
    csv = tmp_path / "targets.csv"
    write_targets_csv(csv, rng.uniform(0, 30, (12, 3)) + [5e5, 4.6e6, 0], np.broadcast_to(np.eye(3) * 1e-6, (12, 3, 3)))
    assert main(["register", str(csv), "--robot", str(ROBOT)]) == 2
    assert capsys.readouterr().err.startswith("error: ")
