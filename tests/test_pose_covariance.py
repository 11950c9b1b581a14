"""The pan-tilt camera's uncertainty at any angles: the chain's covariance kept in calibration.yaml, served by
``lasercal pose --json``, honest at angles never captured.

- the Jacobians behind it (chain factors, the registration's rigid motion about a pivot) against finite differences;
- the strict reader of ``pan_tilt_covariance`` (what it refuses, naming the key);
- folding zero offsets into the chain (``check --update``) carries the covariance exactly;
- honesty, seeded: the synthetic two-camera scene of test_joint (thermal on a pan-tilt, fixed visible) with a common
  rigid registration error moving every target prior, solved, stored through the pipeline's
  ``calibration_from_solution`` into calibration.yaml, read back, and ``Calibration.pose_cov`` (what ``lasercal pose``
  prints, checked once through the CLI) at unseen angles: RMS(error / sigma) per axis is 1 within the sampling slack,
  and the same check without the registration's term fails (so the test can fail). The 100-seed figure of the issue
  is the benchmark's (tools/bench_accuracy.py, "registration" variant, chain_unseen).
"""

from __future__ import annotations

import json
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
import yaml

from lasercal.cli import main
from lasercal.geometry.lie import T_from_right_perturbation, exp_so3, perturb, pivot_motion_jacobian
from lasercal.geometry.pantilt import CHAIN_COMPONENTS, PanTiltChain, chain_pose_jacobian_full
from lasercal.geometry.pose import T_from_xyz_quat, deviation
from lasercal.model import load_calibration, write_calibration
from lasercal.model.calibration import (REGISTRATION_COMPONENTS, ChainCovariance, calibration_from_dict,
                                        calibration_yaml_bytes)
from lasercal.errors import ValidationError
from lasercal.pipeline.calibrate import calibration_from_solution
from lasercal.solve.joint import JointOptions, solve_joint

from test_joint import HUBER, UNSEEN_ANGLES, Scene, make_problem  # noqa: E402  (tests folder on sys.path)

N_SEEDS = 24
Z = 3.0
REG_SIGMA = np.array([0.8e-3, 0.6e-3, 0.7e-3, 0.25e-3, 0.3e-3, 0.4e-3])
"""A registration's per-axis sigma at the fiducials (m, rad): larger than the demo's so that its term matters at the
chain's unseen angles (the test must fail without it)."""
PIVOT = np.array([0.4, 0.1, 0.9])


def _reg_cov() -> np.ndarray:
    rng = np.random.default_rng(3)
    Q, _ = np.linalg.qr(rng.normal(size=(6, 6)))
    corr = Q @ np.diag(rng.uniform(0.3, 1.7, 6)) @ Q.T
    d = np.sqrt(np.diag(corr))
    corr = corr / np.outer(d, d)
    return corr * np.outer(REG_SIGMA, REG_SIGMA)


def _robot_and_registration(problem, cov_reg):
    robot = SimpleNamespace(name="synthetic", body_frame="base_link", path="robot.yaml",
                            cameras={c: SimpleNamespace(frame=f"{c}_optical", mount=m)
                                     for c, m in problem.mounts.items()})
    reg = SimpleNamespace(T_body_scan=np.eye(4), rms_m=0.0002, cov_at_fiducials=cov_reg, centroid_body=PIVOT)
    return robot, reg


def _stored(problem, result, cov_reg):
    """The solution through calibration.yaml's bytes and back (strict reader)."""
    robot, reg = _robot_and_registration(problem, cov_reg)
    content, _ = calibration_yaml_bytes(calibration_from_solution(robot, reg, problem, result), command="test")
    return calibration_from_dict(yaml.safe_load(content), "calibration.yaml"), content


# --- Jacobians -----------------------------------------------------------------------------------------------------

def test_chain_and_pivot_jacobians_match_finite_differences():
    rng = np.random.default_rng(11)
    chain = Scene().chain
    for pan, tilt in [(0.0, 0.0), (0.4, -0.2), (-1.1, 0.5)]:
        T0, G, G_ang = chain_pose_jacobian_full(chain, pan, tilt)
        h = 1e-7
        for j, name in enumerate(CHAIN_COMPONENTS):
            d = np.zeros(18)
            d[j] = h
            c = d.reshape(3, 6)
            moved = PanTiltChain(chain.T_body_pan @ T_from_right_perturbation(c[0, :3], c[0, 3:]),
                                 chain.T_pan_tilt @ T_from_right_perturbation(c[1, :3], c[1, 3:]),
                                 chain.T_tilt_cam @ T_from_right_perturbation(c[2, :3], c[2, 3:]))
            num = deviation(moved.T_body_cam(pan, tilt), T0) / h
            assert np.abs(num - G[:, j]).max() < 1e-6, name
        num_pan = deviation(chain.T_body_cam(pan + h, tilt), T0) / h
        assert np.abs(num_pan - G_ang[:, 0]).max() < 1e-6
    # the registration: every point moved by p -> c + exp(w)(p - c) + v; a pose fitted to them moves with them
    T = perturb(np.eye(4), rng.normal(scale=[2, 2, 2, 1, 1, 1]))
    A = pivot_motion_jacobian(T[:3, 3], PIVOT)
    for j in range(6):
        d = np.zeros(6)
        d[j] = 1e-7
        R = exp_so3(d[3:])
        moved = T.copy()
        moved[:3, :3] = R @ T[:3, :3]
        moved[:3, 3] = PIVOT + R @ (T[:3, 3] - PIVOT) + d[:3]
        assert np.abs(deviation(moved, T) / 1e-7 - A[:, j]).max() < 1e-6


# --- the stored form -----------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def solved():
    problem, truth, _ = make_problem(1, scene=Scene())
    return problem, truth, solve_joint(problem, options=HUBER)


def test_round_trip_and_pose_cli_agree_with_the_solution(solved, tmp_path, capsys):
    problem, _, res = solved
    cov_reg = _reg_cov()
    cal, content = _stored(problem, res, cov_reg)
    assert b"pan_tilt_covariance:" in content
    cc = cal.pan_tilt_cov["ptu"]
    assert cc.parameters[-6:] == REGISTRATION_COMPONENTS and len(cc.parameters) == 20
    path = write_calibration(tmp_path / "calibration.yaml", cal, command="test")
    for pan, tilt in UNSEEN_ANGLES + [(0.0, 0.0)]:
        T_res, C_res = res.pose_cov("thermal", pan, tilt)
        A = pivot_motion_jacobian(T_res[:3, 3], PIVOT)
        expected = C_res + A @ cov_reg @ A.T            # the solve's chain covariance plus the registration's term
        assert main(["pose", str(path), "--camera", "thermal", "--pan-rad", repr(pan), "--tilt-rad", repr(tilt),
                     "--json"]) == 0
        d = json.loads(capsys.readouterr().out)
        assert np.abs(T_from_xyz_quat(d["xyz_m"], d["quat_xyzw"]) - T_res).max() < 1e-12
        cov = np.array(d["cov"])
        assert cov.shape == (6, 6) and np.allclose(cov, expected, rtol=1e-9, atol=1e-18)
        assert np.allclose([d["sigma"][k] for k in ("x_m", "y_m", "z_m", "roll_rad", "pitch_rad", "yaw_rad")],
                           np.sqrt(np.diag(expected)), rtol=1e-9)
    assert main(["pose", str(path), "--camera", "visible", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    T_v, C_v = res.pose_cov("visible")
    A = pivot_motion_jacobian(T_v[:3, 3], PIVOT)
    assert np.allclose(d["cov"], C_v + A @ cov_reg @ A.T, rtol=1e-9, atol=1e-18)


def test_json_export_carries_the_pan_tilt_sigma(solved, tmp_path):
    from lasercal.export.render import ExportOptions, render_export

    problem, _, res = solved
    cal, _ = _stored(problem, res, _reg_cov())
    path = write_calibration(tmp_path / "calibration.yaml", replace(cal, robot_file=None), command="test")
    out = render_export(path, ExportOptions("json", pan_rad=0.2, tilt_rad=-0.05))
    doc = json.loads(out.files[""])
    th = doc["cameras"]["thermal"]
    _, C = cal.pose_cov("thermal", 0.2, -0.05)
    assert np.allclose(th["covariance"], C.ravel(), rtol=1e-12)
    assert th["sigma"]["yaw_rad"] == pytest.approx(np.sqrt(C[5, 5]), rel=1e-12)
    assert len(doc["pan_tilts"]["ptu"]["covariance"]["matrix"]) == 400


def test_zero_offsets_fold_carries_the_covariance_exactly(solved):
    problem, _, res = solved
    cal, _ = _stored(problem, res, _reg_cov())
    chain, cc = cal.pan_tilts["ptu"], cal.pan_tilt_cov["ptu"]
    a, b = 0.0041, -0.0027
    from lasercal.geometry.pose import rot_y, rot_z

    folded = PanTiltChain(chain.T_body_pan @ rot_z(a), chain.T_pan_tilt @ rot_y(b), chain.T_tilt_cam)
    cc2 = cc.with_zero_offsets(a, b)
    for pan, tilt in UNSEEN_ANGLES:
        T1, C1 = cc.pose_cov(chain, pan + a, tilt + b)
        T2, C2 = cc2.pose_cov(folded, pan, tilt)
        assert np.abs(T1 - T2).max() < 1e-12
        assert np.allclose(C1, C2, rtol=1e-9, atol=1e-20)


@pytest.mark.parametrize("edit, key, words", [
    (lambda d: d["pan_tilt_covariance"]["ptu"].update(convention="something else"),
     "pan_tilt_covariance.ptu.convention", ["this lasercal reads"]),
    (lambda d: d["pan_tilt_covariance"]["ptu"]["parameters"].__setitem__(0, "T_body_pan.qq"),
     "pan_tilt_covariance.ptu.parameters", ["unknown"]),
    (lambda d: d["pan_tilt_covariance"]["ptu"]["matrix"].pop(), "pan_tilt_covariance.ptu.matrix", ["20x20"]),
    (lambda d: d["pan_tilt_covariance"]["ptu"]["matrix"][0].__setitem__(1, 1.0), "pan_tilt_covariance.ptu.matrix",
     ["not symmetric"]),
    (lambda d: d["pan_tilt_covariance"].update(head=d["pan_tilt_covariance"]["ptu"]), "pan_tilt_covariance.head",
     ["not a pan-tilt"]),
    (lambda d: d["pan_tilt_covariance"]["ptu"].pop("registration_pivot_body_m"),
     "pan_tilt_covariance.ptu.registration_pivot_body_m", ["missing"]),
])
def test_reader_refuses_a_bad_chain_covariance(solved, tmp_path, edit, key, words):
    problem, _, res = solved
    cal, _ = _stored(problem, res, _reg_cov())
    path = write_calibration(tmp_path / "calibration.yaml", cal, command="test")
    data = yaml.safe_load(path.read_text())
    edit(data)
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    with pytest.raises(ValidationError) as e:
        load_calibration(path)
    msg = str(e.value)
    assert key in msg and all(w in msg for w in words), msg


def test_chain_covariance_checks_its_arguments():
    with pytest.raises(ValueError):
        ChainCovariance(("T_body_pan.rx",), np.eye(2))
    with pytest.raises(ValueError):
        ChainCovariance(("registration.x",), np.eye(1))     # needs a pivot


# --- honesty at angles never captured, through the stored covariance -------------------------------------------------

def _registration_error(problem, rng, cov_reg):
    """The problem with every target prior moved by one rigid error ~ N(0, cov_reg) about PIVOT."""
    d = np.linalg.cholesky(cov_reg) @ rng.standard_normal(6)
    R = exp_so3(d[3:])
    moved = PIVOT + (problem.targets_body - PIVOT) @ R.T + d[:3]
    return replace(problem, targets_body=moved)


@pytest.mark.slow
def test_sigma_at_unseen_angles_is_honest_through_calibration_yaml():
    scene = Scene()
    cov_reg = _reg_cov()
    z_stored, z_chain_only = [], []
    for seed in range(500, 500 + N_SEEDS):
        problem, truth, _ = make_problem(seed, scene=scene, init_angle_rad=np.radians(0.5), init_dist_m=0.02)
        problem = _registration_error(problem, np.random.default_rng(seed + 77), cov_reg)
        res = solve_joint(problem, options=JointOptions(loss="huber", own_estimates=False))
        cal, _ = _stored(problem, res, cov_reg)
        for pan, tilt in UNSEEN_ANGLES:
            T, C = cal.pose_cov("thermal", pan, tilt)
            e = deviation(T, truth.chains["ptu"].T_body_cam(pan, tilt))
            z_stored.append(e / np.sqrt(np.diag(C)))
            z_chain_only.append(e / np.sqrt(np.diag(res.pose_cov("thermal", pan, tilt)[1])))
    rms = np.sqrt((np.array(z_stored) ** 2).mean(axis=0))
    rms_chain = np.sqrt((np.array(z_chain_only) ** 2).mean(axis=0))
    slack = Z / np.sqrt(2 * N_SEEDS)
    print(f"RMS(error / sigma) at unseen angles, stored covariance: {np.round(rms, 3)}; chain only: "
          f"{np.round(rms_chain, 3)} (slack {slack:.2f})")
    assert np.all(np.abs(rms - 1) <= slack), rms
    assert np.any(rms_chain - 1 > slack), f"the registration term does not matter here: {rms_chain}"


# --- the report's pose table on a real calibrate output -------------------------------------------------------------

@pytest.mark.slow
def test_report_gives_the_pan_tilt_sigma_at_zero_and_at_the_captured_extremes(tmp_path_factory):
    import re

    from demo_output import calibrated_demo

    from lasercal.report.html import build_page, fmt_mm, fmt_mrad, load_report_inputs, render_html

    out = calibrated_demo(tmp_path_factory)
    inputs = load_report_inputs(out)
    html = render_html(build_page(inputs))
    cal, details = inputs.calibration, inputs.details
    row = re.search(r'<tr class="pose-row" data-camera="thermal">.*?</tr>', html, re.S).group(0)
    assert "n/a" not in row and "not available" not in row
    _, C0 = cal.pose_cov("thermal", 0.0, 0.0)
    assert fmt_mm(np.sqrt(C0[0, 0])) in row and fmt_mrad(np.sqrt(C0[5, 5])) in row
    rows = re.findall(r'<tr class="chain-sigma-row" data-camera="thermal">(.*?)</tr>', html, re.S)
    pans = [c.pan_tilt["ptu"][0] for c in details.captures.values()]
    tilts = [c.pan_tilt["ptu"][1] for c in details.captures.values()]
    assert rows[0].count("pan = tilt = 0") == 1 and len(rows) >= 3
    for pan, tilt in [(min(pans), None), (max(pans), None), (None, min(tilts)), (None, max(tilts))]:
        cid = next(k for k, c in details.captures.items()
                   if (pan is None or c.pan_tilt["ptu"][0] == pan) and (tilt is None or c.pan_tilt["ptu"][1] == tilt))
        r = next(r for r in rows if f"capture {cid}" in r)
        _, C = cal.pose_cov("thermal", *details.captures[cid].pan_tilt["ptu"])
        assert fmt_mrad(np.sqrt(C[5, 5])) in r
