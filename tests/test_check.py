"""lasercal check (power-up): a 4 mrad pan zero shift is recovered within 0.3 mrad and flagged (exit 1), an
undrifted unit passes (exit 0), --update folds the offsets exactly, and nothing to detect is exit 2.

Thermal-only ROAZ II (the fixed visible render dominates the simulator's time), 0.1 deg scans, once per module.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from lasercal.cli import main
from lasercal.model import load_robot
from lasercal.sim.pantilt import PanTiltOptions
from lasercal.sim.session import SimOptions, simulate_session
from simhelpers import thermal_robot
from test_thermal_8bit import PLANTED, agc_8bit, plant_overconfident

pytestmark = pytest.mark.slow   # a calibration session and power-up sessions are simulated and calibrated

ROOT = Path(__file__).resolve().parents[1]
SEED = 11
SHIFT_RAD = 0.004


def simulate(robot_path, out, plan, n, offset=(0.0, 0.0)):
    simulate_session(load_robot(robot_path), out,
                     SimOptions(seed=SEED, plan=plan, n_captures=n, scan_step_deg=0.1, write_ply=False,
                                pan_tilt=PanTiltOptions(zero_offset_rad=offset)))
    return Path(out)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("check")
    robot = thermal_robot(root / "robot")
    cal = simulate(robot, root / "cal", "calibration", 8)
    assert main(["calibrate", str(cal), "--out", str(root / "calout"), "--no-report", "--quiet"]) == 0
    shifted = simulate(robot, root / "pu4", "powerup", 3, offset=(SHIFT_RAD, 0.0))
    clean = simulate(robot, root / "pu0", "powerup", 3)
    # same seed: the mounting and site are drawn before the plan, so the sessions share the robot's truth
    t_cal = yaml.safe_load((cal / "truth.yaml").read_text())["pan_tilts"]["ptu"]
    t_pu = yaml.safe_load((shifted / "truth.yaml").read_text())["pan_tilts"]["ptu"]
    assert t_cal["T_body_pan"] == t_pu["T_body_pan"] and t_cal["T_tilt_cam"] == t_pu["T_tilt_cam"]
    return {"root": root, "cal": root / "calout" / "calibration.yaml", "shifted": shifted, "clean": clean}


def run_json(capsys, *argv):
    rc = main(["check", *map(str, argv), "--json", "--quiet"])
    return rc, json.loads(capsys.readouterr().out)


def test_shift_recovered_and_flagged(data, capsys):
    rc, shifted = run_json(capsys, data["shifted"], "--calibration", data["cal"])
    rc0, clean = run_json(capsys, data["clean"], "--calibration", data["cal"])
    assert rc == 1 and shifted["status"] == "drift"
    assert rc0 == 0 and clean["status"] == "pass"
    pan = shifted["pan_tilts"]["ptu"]["pan_offset_rad"]
    assert abs(pan - SHIFT_RAD) < 0.0003, pan
    # against the unit's own undrifted reading (the calibration's zero error cancels)
    assert abs(pan - clean["pan_tilts"]["ptu"]["pan_offset_rad"] - SHIFT_RAD) < 0.0003
    assert abs(shifted["pan_tilts"]["ptu"]["tilt_offset_rad"]) < 0.001
    assert "pan_tilts.ptu.pan_offset_rad" in shifted["beyond_tolerance"]
    dev = shifted["cameras"]["thermal"]["deviation"]
    assert set(dev) == {"x_m", "y_m", "z_m", "roll_rad", "pitch_rad", "yaw_rad"}
    assert shifted["pan_tilts"]["ptu"]["sigma"]["pan_offset_rad"] < 0.001  # resolves the tolerance
    print(f"recovered pan offset {pan * 1e3:.4f} mrad (true 4), "
          f"clean {clean['pan_tilts']['ptu']['pan_offset_rad'] * 1e3:.4f}")
    assert shifted["time_s"]["total"] > 0  # reported; the 2 s goal is measured by tools/bench_check.py


def test_tolerance_flag_and_summary(data, capsys):
    rc = main(["check", str(data["shifted"]), "--calibration", str(data["cal"]), "--tolerance-rad", "0.01",
               "--quiet"])
    out = capsys.readouterr().out
    assert rc == 0 and "PASS" in out and "pan offset" in out
    assert len(out.splitlines()) < 25


def test_update_folds_offsets_exactly(data, capsys):
    out = data["root"] / "upd"
    shutil.copytree(data["cal"].parent, out, symlinks=True)
    rc = main(["check", str(data["shifted"]), "--calibration", str(out / "calibration.yaml"), "--update", str(out),
               "--quiet"])
    assert rc == 1
    capsys.readouterr()
    kinds = sorted(p.name.split("-", 1)[1] for p in (out / "history").iterdir() if not p.name.startswith("."))
    assert kinds.count("check") == 1 and kinds.count("calibrate") == 2
    rc, again = run_json(capsys, data["shifted"], "--calibration", out / "calibration.yaml")
    assert rc == 0 and again["status"] == "pass"
    assert abs(again["pan_tilts"]["ptu"]["pan_offset_rad"]) < 1e-6
    # the folding is exact: the corrected chain at the reported angles is the old chain at reported + offset
    from lasercal.model import load_calibration
    old, new = load_calibration(data["cal"]), load_calibration(out / "calibration.yaml")
    a, b = new.extra["power_up_correction"]["offsets_rad"]["ptu"].values()
    for pan, tilt in ((0.3, -0.1), (-0.2, 0.05)):
        np.testing.assert_allclose(new.T_body_cam("thermal", pan, tilt), old.T_body_cam("thermal", pan + a, tilt + b),
                                   atol=1e-12)


def test_nothing_to_see_is_exit_2(data, capsys):
    s = data["root"] / "dark"               # beside the others: the session names its robot by a relative path
    shutil.copytree(data["clean"], s)
    import cv2
    for p in (s / "images" / "thermal").glob("*.png"):
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(p), np.full_like(img, int(np.median(img))))
    rc = main(["check", str(s), "--calibration", str(data["cal"]), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    print(err[-1:])
    assert rc == 2 and err and err[-1].startswith("error:")
    assert "roaz2t.yaml" not in err[-1]     # the images, not a robot file the copy could not find


def test_missing_or_corrupt_details_is_an_error(data, capsys, tmp_path):
    """No silent fallback to the session's scan: the details file is named with the fixes."""
    out = tmp_path / "nodetails"
    out.mkdir()
    shutil.copy(data["cal"], out / "calibration.yaml")
    rc = main(["check", str(data["clean"]), "--calibration", str(out / "calibration.yaml"), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("error:")
    assert str(out / "calibration_details.json") in err[0] and "--use-session-scan" in err[0]
    (out / "calibration_details.json").write_text("{\"schema_version\": 1, \"targets\": ")
    rc = main(["check", str(data["clean"]), "--calibration", str(out / "calibration.yaml"), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "not valid JSON" in err[0] and "calibration_details.json" in err[0]


def test_use_session_scan_says_so_and_checks(data, capsys, tmp_path):
    """--use-session-scan: the targets come from the session's own scan (said in the progress), same verdict."""
    out = tmp_path / "nodetails"
    out.mkdir()
    shutil.copy(data["cal"], out / "calibration.yaml")
    rc = main(["check", str(data["shifted"]), "--calibration", str(out / "calibration.yaml"), "--use-session-scan"])
    captured = capsys.readouterr()
    assert rc == 1 and "DRIFT" in captured.out and "targets from the session scan" in captured.out
    assert "--use-session-scan; slower" in captured.err


def test_8bit_thermal_frames_and_an_implausible_detection(data, capsys, monkeypatch):
    """The power-up check on 8-bit AGC thermal frames finds the same 4 mrad shift as on 16-bit counts, and an
    implausible detection planted in every image is dropped with its reason (in the per-image status), not used."""
    import cv2
    s = data["root"] / "pu8"                # beside the others: the session names its robot by a relative path
    shutil.copytree(data["shifted"], s)
    for p in sorted((s / "images" / "thermal").glob("*.png")):
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        assert img.dtype == np.uint16 and cv2.imwrite(str(p), agc_8bit(img))
    assert cv2.imread(str(p), cv2.IMREAD_UNCHANGED).dtype == np.uint8
    rc16, counts = run_json(capsys, data["shifted"], "--calibration", data["cal"])
    plant_overconfident(monkeypatch)
    rc = main(["check", str(s), "--calibration", str(data["cal"]), "--json", "--quiet"])
    captured = capsys.readouterr()
    assert captured.out.startswith("{"), captured.err
    agc = json.loads(captured.out)
    pan, pan16 = agc["pan_tilts"]["ptu"]["pan_offset_rad"], counts["pan_tilts"]["ptu"]["pan_offset_rad"]
    statuses = [t for cams in agc["captures"].values() for t in cams.values()]
    print(f"8-bit: pan offset {pan * 1e3:.4f} mrad (16-bit {pan16 * 1e3:.4f}); {statuses[0]}")
    assert rc == rc16 == 1 and agc["status"] == "drift"
    assert abs(pan - SHIFT_RAD) < 0.0003 and abs(pan - pan16) < 0.0002
    assert statuses and all("dropped:" in t and PLANTED in t for t in statuses)
