"""lasercal history: the table and plot of camera drift and zero offsets across an output folder's versions.

Built from the demo's real calibration (tests/demo_output.py, calibrated once per test session): a calibrate
version, a check, and a corrected calibration whose chain is moved by a known pan offset.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from demo_output import calibrated_demo, copy_output
from lasercal.cli import main
from lasercal.geometry.pantilt import PanTiltChain
from lasercal.geometry.pose import rot_z
from lasercal.model import load_calibration
from lasercal.model.calibration import calibration_yaml_bytes
from lasercal.model.history import add_version



@pytest.mark.slow
def test_history_table_json_plot(tmp_path, tmp_path_factory, capsys):
    out = copy_output(calibrated_demo(tmp_path_factory), tmp_path / "out", ("calibration.yaml",))
    cal = load_calibration(out / "calibration.yaml")
    add_version(out, "calibrate", {"calibration.yaml": (out / "calibration.yaml").read_bytes()}, {"command": "t"})
    check = {"status": "drift", "pan_tilts": {"ptu": {"pan_offset_rad": 0.004, "tilt_offset_rad": -0.0002}},
             "cameras": {"thermal": {"deviation": {"x_m": 0.0, "y_m": 0.0, "z_m": 0.0, "roll_rad": 0.0,
                                                   "pitch_rad": 0.0, "yaw_rad": 0.0}}}}
    add_version(out, "check", {"check.json": json.dumps(check).encode()}, {"command": "t"})
    ch = cal.pan_tilts["ptu"]
    from dataclasses import replace
    moved = replace(cal, pan_tilts={"ptu": PanTiltChain(ch.T_body_pan @ rot_z(0.004), ch.T_pan_tilt, ch.T_tilt_cam)})
    add_version(out, "calibrate", {"calibration.yaml": calibration_yaml_bytes(moved, "t")[0]},
                {"command": "t", "corrected_by_check": 2})
    assert main(["history", str(out), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    rows = data["versions"]
    assert [r["kind"] for r in rows] == ["calibrate", "check", "calibrate"]
    assert rows[1]["offsets"]["ptu"]["pan_offset_rad"] == 0.004 and rows[1]["status"] == "drift"
    # the corrected calibration's thermal camera turned by ~4 mrad about the (nearly vertical) pan axis
    yaw = rows[2]["cameras"]["thermal"]["yaw_rad"]
    assert abs(abs(yaw) - 0.004) < 0.0003
    assert np.allclose(list(rows[0]["cameras"]["thermal"].values()), 0)
    assert (out / "history.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["history", str(out)]) == 0
    text = capsys.readouterr().out
    assert "zero offsets" in text and "corrected by check 2" in text


def test_history_without_versions_is_exit_2(tmp_path, capsys):
    assert main(["history", str(tmp_path)]) == 2
    assert capsys.readouterr().err.startswith("error:")
