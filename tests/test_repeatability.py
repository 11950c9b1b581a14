"""lasercal repeatability against simulated ROAZ II Tests 1 (fixed) and 2 (excursion) with injected jitter.

The true per-capture poses are in truth.yaml: the reported std must match their true spread within 20 % on the
axes the mechanism moves (rotations: 4 mrad jitter against ~0.04 mrad estimation noise), and the estimation share
(from the covariance) must match the spread of the estimates about the truth. One thermal-only robot (the visible
render is the slow part of the simulator), coarse 0.1 deg scans, simulated once per module.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from lasercal.cli import main
from lasercal.geometry.pose import AXES, T_from_pose_dict, deviation, mean_pose
from lasercal.model import load_calibration, load_robot, load_session
from lasercal.sim.pantilt import PanTiltOptions
from lasercal.sim.session import SimOptions, simulate_session
from simhelpers import thermal_robot

pytestmark = pytest.mark.slow   # repeatability sessions are simulated and calibrated

ROOT = Path(__file__).resolve().parents[1]
JITTER_RAD = 0.004
SEED = 5


def simulate(robot_path, out, plan, n, jitter=0.0003, offset=(0.0, 0.0)):
    simulate_session(load_robot(robot_path), out,
                     SimOptions(seed=SEED, plan=plan, n_captures=n, scan_step_deg=0.1, write_ply=False,
                                pan_tilt=PanTiltOptions(jitter_rad=jitter, zero_offset_rad=offset)))
    return Path(out)


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    from lasercal.commands.calibrate import run as _  # noqa: F401  (import check)

    root = tmp_path_factory.mktemp("repeat")
    robot = thermal_robot(root / "robot")
    cal_session = simulate(robot, root / "cal", "calibration", 8)
    assert main(["calibrate", str(cal_session), "--out", str(root / "calout"), "--no-report", "--quiet"]) == 0
    return {"root": root, "calibration": root / "calout" / "calibration.yaml",
            "fixed": simulate(robot, root / "fixed", "fixed", 8, jitter=JITTER_RAD),
            "excursion": simulate(robot, root / "excursion", "excursion", 8, jitter=JITTER_RAD)}


def true_and_estimated(result, session_dir):
    truth = yaml.safe_load((session_dir / "truth.yaml").read_text())
    g = result.groups[0]
    T_true = [T_from_pose_dict(truth["captures"][c]["cameras"]["thermal"]["T_body_cam"]) for c in g.capture_ids]
    T_est = [result.run.result.captures[c]["thermal"].own.T_body_cam for c in g.capture_ids]
    spread = np.array([deviation(T, mean_pose(T_true)) for T in T_true]).std(axis=0, ddof=1)
    err = np.array([deviation(a, b) for a, b in zip(T_est, T_true)])
    return spread, err.std(axis=0, ddof=1)


@pytest.fixture(scope="module")
def excursion_result(sessions):
    from lasercal.pipeline.repeatability import repeatability, resolve_tolerance

    session = load_session(sessions["excursion"])
    tol, src = resolve_tolerance(session.robot, None, None)
    return repeatability(session, load_calibration(sessions["calibration"]), "thermal", tol, src)


def test_excursion_std_matches_true_spread(excursion_result, sessions):
    r = excursion_result
    assert len(r.groups) == 1 and r.groups[0].n >= 6
    spread, err_std = true_and_estimated(r, sessions["excursion"])
    g = r.groups[0]
    moved = spread > 3 * g.estimation_std
    assert moved[3:].sum() >= 2, f"{spread=} {g.estimation_std=}"
    for i in np.flatnonzero(moved):
        assert 0.8 <= g.std[i] / spread[i] <= 1.2, (AXES[i], g.std[i], spread[i])
        assert 0.8 <= g.mechanism_std[i] / spread[i] <= 1.2, (AXES[i], g.mechanism_std[i], spread[i])
    # the estimation share: the covariance's sigma against the estimates' true error spread (8 samples: +-50 %)
    for i in range(6):
        assert 0.5 <= g.estimation_std[i] / err_std[i] <= 2.0, (AXES[i], g.estimation_std[i], err_std[i])
    # the robot file's tolerance (2 mrad) fails the 4 mrad jitter on the pan axis
    assert r.tolerance_source == "robot file" and r.passed is False


def test_fixed_cli_json_table_png(sessions, capsys):
    out = sessions["root"] / "rep_out"
    rc = main(["repeatability", str(sessions["fixed"]), "--calibration", str(sessions["calibration"]), "--camera",
               "thermal", "--json", "--out", str(out), "--quiet", "--tolerance-rad", "0.02", "--tolerance-m", "0.01"])
    assert rc == 0
    data = json.loads(capsys.readouterr().out)
    (g,) = data["groups"]
    assert set(g["std"]) == set(AXES) and g["n"] >= 6
    assert g["pan_rad"] is not None and g["tilt_rad"] is not None
    for key in ("mean_from_calibration", "max_abs", "estimation_std", "mechanism_std", "pass"):
        assert set(g[key]) == set(AXES)
    assert all(g["pass"].values()) and data["pass"] is True
    assert len(g["per_capture"]) == g["n"] and set(g["per_capture"][0]["from_calibration"]) == set(AXES)
    for a in AXES:
        m = g["mechanism_std"][a] ** 2 + g["estimation_std"][a] ** 2
        assert g["std"][a] ** 2 == pytest.approx(m, rel=1e-6) or g["mechanism_std"][a] == 0.0
    truth = yaml.safe_load((sessions["fixed"] / "truth.yaml").read_text())
    T = [T_from_pose_dict(truth["captures"][p["capture"]]["cameras"]["thermal"]["T_body_cam"])
         for p in g["per_capture"]]
    spread = np.array([deviation(t, mean_pose(T)) for t in T]).std(axis=0, ddof=1)
    for i, a in enumerate(AXES):
        if spread[i] > 3 * g["estimation_std"][a]:
            assert 0.8 <= g["std"][a] / spread[i] <= 1.2, (a, g["std"][a], spread[i])
    png = (out / "repeatability_thermal.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads((out / "repeatability_thermal.json").read_text())["camera"] == "thermal"
    table = (out / "repeatability_thermal.txt").read_text()
    for label in ("Roll", "Pitch", "Yaw", "P_x", "P_y", "P_z"):
        assert label in table


def test_bad_camera_is_one_error_line(sessions, capsys):
    rc = main(["repeatability", str(sessions["fixed"]), "--calibration", str(sessions["calibration"]),
               "--camera", "nope", "--quiet"])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and "thermal" in err[0]


def test_group_stats_pure():
    from lasercal.geometry.pose import perturb
    from lasercal.solve.repeatability import group_by_angles, group_stats

    rng = np.random.default_rng(0)
    T0 = perturb(np.eye(4), [1.0, 0.2, 1.5, 0.3, -0.2, 1.1])
    sig = np.array([0.001, 0.002, 0.001, 0.003, 0.001, 0.002])
    Ts = [perturb(T0, rng.normal(scale=sig)) for _ in range(400)]
    g = group_stats([f"c{i}" for i in range(400)], Ts, [np.diag((sig / 10) ** 2)] * 400, [T0] * 400, sig * 2)
    np.testing.assert_allclose(g.std, sig, rtol=0.12)
    np.testing.assert_allclose(g.estimation_std, sig / 10)
    assert g.passed.all() and np.abs(g.mean_from_calibration).max() < 4 * sig.max() / 20
    assert group_by_angles({"a": (0.1, 0.0), "b": (0.3, 0.0), "c": (0.1005, 0.0001), "d": None}) == \
        [["a", "c"], ["b"], ["d"]]
