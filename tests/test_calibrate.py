"""`lasercal calibrate` end to end on the bundled demo session, against its ground truth, and on bad input.

The demo is a small session (0.1 deg scan, 8 thermal captures, 3 visible): accuracy is checked against the
reported sigmas (normalised errors), the absolute acceptance figures belong to the accuracy benchmark at FARO
resolution (tools/bench_accuracy.py).
"""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from demo_output import calibrated_demo
from lasercal.cli import main
from lasercal.geometry.pose import T_from_pose_dict, T_from_xyz_quat, deviation, deviation_from_dict
from lasercal.model import load_calibration
from lasercal.model.details import load_details
from lasercal.model.history import versions

pytestmark = pytest.mark.slow   # end-to-end calibrations of simulated sessions

DEMO = Path(__file__).resolve().parents[1] / "scans" / "roaz2_demo"


@pytest.fixture(scope="module")
def truth():
    return yaml.safe_load((DEMO / "truth.yaml").read_text())


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    """The demo calibrated once per test session (shared with the report tests: read only)."""
    return calibrated_demo(tmp_path_factory)


def test_outputs_written(out):
    for name in ("calibration.yaml", "calibration_details.json", "calibration.log", "report.html"):
        assert (out / name).is_file(), name
    cal = load_calibration(out / "calibration.yaml")
    assert cal.robot == "roaz2" and set(cal.cameras) == {"visible", "thermal"} and "ptu" in cal.pan_tilts
    text = (out / "calibration.yaml").read_text()
    assert "nan" not in text.lower() and "inf" not in text.lower().replace("info", "")
    assert "command: lasercal calibrate" in text
    vs = versions(out)
    assert [v.kind for v in vs] == ["calibrate"]
    assert (vs[0].path / "calibration.yaml").read_bytes() == (out / "calibration.yaml").read_bytes()
    details = load_details(out / "calibration_details.json")
    assert details.provenance.inputs["scan"].startswith("sha256:") and details.captures
    assert details.provenance.command == cal.generated["command"]
    assert set(details.targets) and all(im.used for c in details.captures.values() for im in c.cameras.values())


def test_fixed_camera_against_truth(out, truth):
    """The visible camera's error is within 4 of its reported sigmas per axis (sigma includes the registration)."""
    cal = load_calibration(out / "calibration.yaml")
    cam = cal.cameras["visible"]
    dev = deviation(cam.T_body_cam, T_from_pose_dict(truth["cameras"]["visible"]["T_body_cam"]))
    z = dev / deviation_from_dict(cam.sigma)
    print(f"visible error {np.round(dev[:3] * 1e3, 2)} mm {np.round(dev[3:] * 1e3, 3)} mrad, normalised "
          f"{np.round(z, 2)}")
    assert np.abs(z).max() < 4
    assert np.abs(dev[:3]).max() < 0.006 and np.abs(dev[3:]).max() < 0.002


def test_thermal_captures_against_truth(out, truth):
    """Each thermal capture's own pose is within 4 sigma of the truth per axis; the chain reproduces the captured
    poses at the captures' reported angles (few mm, mrad: the per-move jitter is part of the difference)."""
    cal = load_calibration(out / "calibration.yaml")
    worst = 0.0
    n = 0
    for cid, cams in cal.captures.items():
        if "thermal" not in cams:
            continue
        n += 1
        est = cams["thermal"]
        T_true = T_from_pose_dict(truth["captures"][cid]["cameras"]["thermal"]["T_body_cam"])
        dev = deviation(est.T_body_cam, T_true)
        worst = max(worst, np.abs(dev / deviation_from_dict(est.sigma)).max())
        assert np.abs(dev[:3]).max() < 0.01 and np.abs(dev[3:]).max() < 0.003
    assert n >= 4 and worst < 4


def test_chain_at_unseen_angles(out, truth):
    """The pan-tilt model at angles never captured agrees with the true chain (within 1 cm and 3 mrad on this
    coarse demo; the benchmark checks the 5 mm / 1 mrad goal at FARO resolution)."""
    from lasercal.geometry.pantilt import PanTiltChain

    cal = load_calibration(out / "calibration.yaml")
    pt = truth["pan_tilts"]["ptu"]
    true_chain = PanTiltChain(*(T_from_pose_dict(pt[k]) for k in ("T_body_pan", "T_pan_tilt", "T_tilt_cam")))
    for pan, tilt in [(0.0, 0.0), (0.2, -0.1), (-0.3, 0.05)]:
        dev = deviation(cal.T_body_cam("thermal", pan, tilt), true_chain.T_body_cam(pan, tilt))
        assert np.abs(dev[:3]).max() < 0.01 and np.abs(dev[3:]).max() < 0.003, (pan, tilt, dev)


def test_pose_command_on_result(out, capsys):
    cal = load_calibration(out / "calibration.yaml")
    assert main(["pose", str(out / "calibration.yaml"), "--camera", "thermal", "--pan-rad", "0.1",
                 "--tilt-rad", "-0.05", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert np.abs(T_from_xyz_quat(d["xyz_m"], d["quat_xyzw"]) - cal.T_body_cam("thermal", 0.1, -0.05)).max() < 1e-12


def copy_session(tmp_path) -> Path:
    """A copy of the demo whose session.yaml names the robot by absolute path."""
    s = tmp_path / "session"
    shutil.copytree(DEMO, s)
    data = yaml.safe_load((s / "session.yaml").read_text())
    data["robot"] = str((DEMO / data["robot"]).resolve())
    (s / "session.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    return s


def test_missing_image_is_skipped_and_counted(tmp_path, capsys):
    s = copy_session(tmp_path)
    (s / "images" / "thermal" / "c002.png").unlink()
    out = tmp_path / "out"
    assert main(["calibrate", str(s), "--out", str(out), "--quiet", "--no-report"]) == 0
    text = capsys.readouterr().out
    assert "images skipped" in text
    details = load_details(out / "calibration_details.json")
    reasons = {(k.capture, k.camera): k.reason for k in details.diagnostics.skipped}
    assert "not found" in reasons[("c002", "thermal")]
    assert details.image("c002", "thermal").status == "skipped" and not details.image("c002", "thermal").detections
    assert "c002" not in load_calibration(out / "calibration.yaml").captures


def test_a_second_run_keeps_the_first(tmp_path, out):
    """Calibrating into the same folder adds a version; the first one stays as it was."""
    out2 = tmp_path / "out"
    shutil.copytree(out, out2, symlinks=True)   # as cp -r does: OUT/current stays a link
    first = (out2 / "calibration.yaml").read_bytes()
    assert main(["calibrate", str(DEMO), "--out", str(out2), "--quiet", "--no-report"]) == 0
    vs = versions(out2)
    assert [v.number for v in vs] == [1, 2]
    assert (vs[0].path / "calibration.yaml").read_bytes() == first


def test_nothing_solvable_is_an_error_and_writes_nothing(tmp_path, capsys):
    """Every image unreadable: one error line, exit 2, no calibration.yaml."""
    s = copy_session(tmp_path)
    for p in (s / "images").rglob("*.png"):
        p.write_bytes(b"not a png")
    out = tmp_path / "out"
    assert main(["calibrate", str(s), "--out", str(out), "--quiet", "--no-report"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "no capture" in err
    assert not (out / "calibration.yaml").exists()


@pytest.mark.slow
def test_a_capture_at_wrong_angles_is_flagged_and_left_out(tmp_path, capsys):
    """The session says c003 was taken 15 mrad (7.5 prior sigmas) from where the unit really was: its detections
    fit the chain only at other angles, so the capture fails its leave-one-capture-out test; it is left out of the
    chain and of calibration.yaml, and the reason reaches the warnings, the details and the report (issue 18)."""
    s = copy_session(tmp_path)
    data = yaml.safe_load((s / "session.yaml").read_text())
    cap = next(c for c in data["captures"] if c["id"] == "c003")
    cap["pan_tilt"]["ptu"]["pan_rad"] += 0.015
    (s / "session.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    out = tmp_path / "out"
    assert main(["calibrate", str(s), "--out", str(out), "--quiet"]) == 0
    details = json.loads((out / "calibration_details.json").read_text())
    flagged = {(f["capture"], f["camera"]): f for f in details["diagnostics"]["flagged_captures"]}
    assert set(flagged) == {("c003", "thermal")}, details["diagnostics"]["flagged_captures"]
    f = flagged[("c003", "thermal")]
    assert f["code"] == "integrity" and f["p_value"] < 1e-4 and "left out of the chain" in f["message"]
    assert f["message"] in details["diagnostics"]["warnings"]
    assert details["captures"]["c003"]["cameras"]["thermal"]["status"] == "flagged"
    assert "thermal" not in load_calibration(out / "calibration.yaml").captures.get("c003", {})
    assert "leave-one-capture-out" in (out / "report.html").read_text()
