"""lasercal pose: the calibrated chain evaluated at any angles, exactly (1e-12) as the geometry core does."""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lasercal.cli import main
from lasercal.geometry.pantilt import PanTiltChain
from lasercal.geometry.pose import T_from_R_t, T_from_xyz_quat
from lasercal.model import CameraResult, Calibration, write_calibration


def random_T(rng, s=0.5):
    return T_from_R_t(Rotation.random(random_state=rng).as_matrix(), rng.normal(scale=s, size=3))


@pytest.fixture
def cal_path(tmp_path):
    rng = np.random.default_rng(5)
    chain = PanTiltChain(random_T(rng), random_T(rng, 0.1), random_T(rng, 0.05))
    cal = Calibration(robot="roaz2", body_frame="base_link", generated={}, T_body_scan=random_T(rng, 1e5),
                      T_body_scan_rms_m=0.001,
                      cameras={"visible": CameraResult("visible_optical", "body", random_T(rng)),
                               "thermal": CameraResult("thermal_optical", "ptu", None)},
                      pan_tilts={"ptu": chain})
    path = tmp_path / "calibration.yaml"
    write_calibration(path, cal, command="test")
    return path, cal


def test_pose_at_angles_matches_chain(cal_path, capsys):
    path, cal = cal_path
    for pan, tilt in [(0.0, 0.0), (0.31, -0.12), (-1.2, 0.4)]:
        assert main(["pose", str(path), "--camera", "thermal", "--pan-rad", str(pan), "--tilt-rad", str(tilt),
                     "--json"]) == 0
        d = json.loads(capsys.readouterr().out)
        T = T_from_xyz_quat(d["xyz_m"], d["quat_xyzw"])
        assert np.abs(T - cal.pan_tilts["ptu"].T_body_cam(pan, tilt)).max() < 1e-12
    assert main(["pose", str(path), "--camera", "visible", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert np.abs(T_from_xyz_quat(d["xyz_m"], d["quat_xyzw"]) - cal.cameras["visible"].T_body_cam).max() < 1e-12


@pytest.mark.parametrize("argv, words", [
    (["--camera", "thermal"], ["pan-tilt 'ptu'", "give both angles"]),
    (["--camera", "visible", "--pan-rad", "0.1"], ["fixed to the body"]),
    (["--camera", "lidar"], ["no camera 'lidar'", "visible, thermal"]),
])
def test_pose_errors(cal_path, capsys, argv, words):
    path, _ = cal_path
    assert main(["pose", str(path), *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1
    for w in words:
        assert w in err
