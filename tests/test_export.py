"""lasercal export: every format read back by an independent reader equals the calibration.

URDF / xacro through yourdfpy (and the xacro package), tf2 command lines / params / launch parsed back, Kalibr
camchain through yaml, OpenCV through cv2.FileStorage, camera_info through the model's reader; merging into a
hand-written URDF (pan axis 0 0 -1, tilt axis 0 -1 0, frames turned by -pi/2, like the FLIR PTU-D46 description)
keeps every byte outside the replaced origins. Poses to 1e-9 (float64 text round trips give ~1e-15).
"""

import argparse
import ast
import json
import re
import shlex
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from lasercal.cli import main
from lasercal.geometry.pantilt import PanTiltChain
from lasercal.geometry.pose import (T_from_R_t, T_from_xyz_quat, T_from_xyz_rpy, deviation_from_dict, invert,
                                    rot_y, rot_z)
from lasercal.model import CameraResult, Calibration, CaptureResult, load_camera_info, load_robot, write_calibration

ROBOTS = Path(__file__).resolve().parents[1] / "robots"
TOL = 1e-9
ANGLES = [(0.0, 0.0), (0.37, -0.21), (-1.9, 1.05), (2.8, -1.4), (-0.05, 0.6)]


def random_T(rng, s=0.5):
    return T_from_R_t(Rotation.random(random_state=rng).as_matrix(), rng.normal(scale=s, size=3))


def sigma(rng):
    return dict(zip(("x_m", "y_m", "z_m", "roll_rad", "pitch_rad", "yaw_rad"), rng.uniform(1e-4, 5e-3, 6)))


def make_calibration(rng, robot_file=None, cov_visible=None) -> Calibration:
    chain = PanTiltChain(random_T(rng), random_T(rng, 0.1), random_T(rng, 0.05))
    T_vis = random_T(rng)
    return Calibration(
        robot="roaz2", body_frame="base_link", generated={}, T_body_scan=random_T(rng, 1e5), T_body_scan_rms_m=0.002,
        cameras={"visible": CameraResult("visible_optical", "body", T_vis, sigma(rng), 0.31, cov_visible),
                 "thermal": CameraResult("thermal_optical", "ptu", None, sigma(rng), 0.42)},
        pan_tilts={"ptu": chain},
        captures={"c001": {"visible": CaptureResult(random_T(rng), sigma(rng), 0.3, 12)}},
        robot_file=robot_file)


@pytest.fixture
def robot_file(tmp_path):
    d = tmp_path / "robots"
    d.mkdir()
    for name in ("roaz2.yaml", "roaz2_thermal.yaml", "roaz2_visible.yaml"):
        shutil.copy(ROBOTS / name, d / name)
    return d / "roaz2.yaml"


@pytest.fixture
def cov_visible():
    A = np.random.default_rng(3).normal(size=(6, 6)) * 1e-3
    return A @ A.T


@pytest.fixture
def cal(tmp_path, robot_file, cov_visible):
    """A calibration naming its robot by a relative robot_file, with a full covariance for 'visible'."""
    rng = np.random.default_rng(11)
    out = tmp_path / "out"
    c = make_calibration(rng, robot_file="../robots/roaz2.yaml", cov_visible=cov_visible)
    path = out / "calibration.yaml"
    write_calibration(path, c, command="test")
    return path, c


@pytest.fixture
def bare_cal(tmp_path):
    """A calibration with no robot_file (intrinsics only through --robot)."""
    c = make_calibration(np.random.default_rng(12))
    path = tmp_path / "bare" / "calibration.yaml"
    write_calibration(path, c, command="test")
    return path, c


def run_ok(argv, capsys):
    rc = main(["export", *map(str, argv)])
    out = capsys.readouterr()
    assert rc == 0, out.err
    return out.out, out.err


def run_error(argv, capsys, *words):
    rc = main(["export", *map(str, argv)])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith("error: ") and err.count("\n") == 1, err
    for w in words:
        assert w in err, err
    return err


def urdf_T(path, frame, cfg=None):
    import yourdfpy

    u = yourdfpy.URDF.load(str(path), build_scene_graph=True, load_meshes=False)
    if cfg:
        u.update_cfg({k: float(v) for k, v in cfg.items()})
    return u.get_transform(frame, "base_link")


# --- URDF ------------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("flags", [[], ["--no-camera-links"]])
def test_urdf_chain_equals_calibration(cal, tmp_path, capsys, flags):
    import yourdfpy

    path, c = cal
    out = tmp_path / "robot.urdf"
    run_ok([path, "--format", "urdf", "--out", out, *flags], capsys)
    u = yourdfpy.URDF.load(str(out), build_scene_graph=True, load_meshes=False)
    assert np.abs(u.get_transform("visible_optical", "base_link") - c.T_body_cam("visible")).max() < TOL
    for pan, tilt in ANGLES:
        u.update_cfg({"ptu_pan_joint": pan, "ptu_tilt_joint": tilt})
        assert np.abs(u.get_transform("thermal_optical", "base_link") - c.T_body_cam("thermal", pan, tilt)).max() < TOL
    joints = u.robot.joints
    pan_j = next(j for j in joints if j.name == "ptu_pan_joint")
    assert pan_j.type == "revolute" and np.allclose(pan_j.axis, [0, 0, 1]) and pan_j.limit.upper == pytest.approx(np.pi)
    assert np.allclose(next(j for j in joints if j.name == "ptu_tilt_joint").axis, [0, 1, 0])
    links = {link.name for link in u.robot.links}
    assert ("visible_link" in links) == (not flags)
    if not flags:  # body-aligned link: the optical frame is its child by rpy (-pi/2, 0, -pi/2)
        T_link_opt = invert(u.get_transform("visible_link", "base_link")) @ u.get_transform("visible_optical",
                                                                                          "base_link")
        assert np.abs(T_link_opt - T_from_xyz_quat([0, 0, 0], [-0.5, 0.5, -0.5, 0.5])).max() < TOL


def test_urdf_pan_joint_origin_is_T_body_pan(cal, tmp_path, capsys):
    import yourdfpy

    path, c = cal
    out = tmp_path / "robot.urdf"
    run_ok([path, "--format", "urdf", "--out", out], capsys)
    u = yourdfpy.URDF.load(str(out), build_scene_graph=True, load_meshes=False)
    u.update_cfg({"ptu_pan_joint": 0.0, "ptu_tilt_joint": 0.0})
    chain = c.pan_tilts["ptu"]
    assert np.abs(u.get_transform("ptu_pan_link", "base_link") - chain.T_body_pan).max() < TOL
    assert np.abs(u.get_transform("ptu_tilt_link", "ptu_pan_link") - chain.T_pan_tilt).max() < TOL


def test_xacro_through_xacro_package(cal, tmp_path, capsys):
    xacro = pytest.importorskip("xacro")
    path, c = cal
    src = tmp_path / "robot.urdf.xacro"
    run_ok([path, "--format", "xacro", "--out", src, "--pan-limits", "-2.5", "2.5"], capsys)
    text = src.read_text()
    assert 'xmlns:xacro="http://www.ros.org/wiki/xacro"' in text and "<xacro:property" in text and "${pi/2}" not in text
    assert "${-pi/2}" in text
    out = tmp_path / "robot.urdf"
    out.write_text(xacro.process_file(str(src)).toprettyxml(indent="  "))
    for pan, tilt in ANGLES[:3]:
        T = urdf_T(out, "thermal_optical", {"ptu_pan_joint": pan, "ptu_tilt_joint": tilt})
        assert np.abs(T - c.T_body_cam("thermal", pan, tilt)).max() < TOL
    assert np.abs(urdf_T(out, "visible_optical") - c.T_body_cam("visible")).max() < TOL


HAND_URDF = """<?xml version="1.0" encoding="utf-8"?>
<!-- ROAZ II, hand-written.  A commented-out joint must survive:
  <joint name="thermal_joint" type="fixed"><origin xyz="9 9 9"/></joint> -->
<robot name="roaz2">
  <link name="base_link">
    <visual><geometry><box size="4.2 2.0 0.8"/></geometry></visual>
  </link>
  <link name="mast_link"/>
  <joint name="mast_joint" type="fixed">
    <parent link="base_link"/>
    <child link="mast_link"/>
    <origin xyz="1.2 0 1.4" rpy="0 0 0"/>
  </joint>
  <link name="ptu_base_link"/>
  <joint name="ptu_base_joint" type="fixed">
    <parent link="mast_link"/>
    <child  link="ptu_base_link"/>
    <origin xyz="0.05 0 0.1"   rpy="0 0 -1.5707963267948966" />
  </joint>
  <link name="ptu_pan_link"><visual><geometry><cylinder radius="0.04" length="0.06"/></geometry></visual></link>
  <link name="ptu_tilt_link"/>
  <link name="ptu_mount_link"/>
  <link name="thermal_link"/>
  <link name="thermal_optical"/>
  <link name="visible_optical"/>
  <joint name="ptu_pan" type="revolute">
    <parent link="ptu_base_link"/>
    <child link="ptu_pan_link"/>
    <origin rpy='0 0 0' xyz='0 0 0.066'/>
    <axis xyz="0 0 -1"/>
    <limit lower="-2.775" upper="2.775" effort="30" velocity="1"/>
    <calibration rising="0.0"/>
  </joint>
  <joint name="ptu_tilt" type="revolute">
    <parent link="ptu_pan_link"/>
    <child link="ptu_tilt_link"/>
    <origin xyz="0 0 0.04" rpy="-1.5707963267948966 0 0"></origin>
    <axis xyz="0 -1 0"/>
    <limit lower="-0.82" upper="0.52" effort="30" velocity="1"/>
  </joint>
  <joint name="ptu_mount" type="fixed">
    <parent link="ptu_tilt_link"/>
    <child link="ptu_mount_link"/>
    <origin xyz="0 -0.039 0" rpy="1.5707963267948966 0 0"/>
  </joint>
  <joint name="thermal_joint" type="fixed">
    <parent link="ptu_mount_link"/>
    <child link="thermal_link"/>
  </joint>
  <joint name="thermal_optical_joint" type="fixed">
    <parent link="thermal_link"/>
    <child link="thermal_optical"/>
    <origin xyz="0 0 0" rpy="-1.5707963267948966 0 -1.5707963267948966"/>
  </joint>
  <joint name="visible_joint" type="fixed">
    <parent link="base_link"/>
    <child link="visible_optical"/>
    <origin xyz="1.65 0.3 1.18"/>
  </joint>
  <transmission name="pan_trans">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="ptu_pan"><hardwareInterface>PositionJointInterface</hardwareInterface></joint>
    <actuator name="pan_motor"><mechanicalReduction>1</mechanicalReduction></actuator>
  </transmission>
</robot>
"""

_BLANK = re.compile(r"""(xyz|rpy)(\s*=\s*)(["']).*?\3""")


def _joint_block(text, name):
    *_, m = re.finditer(r'\n  <joint name="%s" type="\w+">\n.*?</joint>' % re.escape(name), text, re.S)
    return m.start(), m.end()


def test_merge_keeps_everything_else_and_reproduces_chain(cal, tmp_path, capsys):
    path, c = cal
    src = tmp_path / "hand.urdf"
    src.write_bytes(HAND_URDF.encode())
    out = tmp_path / "merged.urdf"
    _, err = run_ok([path, "--format", "urdf", "--into", src, "--out", out], capsys)
    assert "<calibration> tag" in err
    merged = out.read_text()
    assert src.read_text() == HAND_URDF  # the input is untouched
    # outside the calibrated joints' <origin> tags nothing changed, byte for byte
    changed = {"ptu_pan", "ptu_tilt", "visible_joint"}
    a, b = HAND_URDF, merged
    for name in sorted(changed):
        (i0, i1), (j0, j1) = _joint_block(a, name), _joint_block(b, name)
        blk_a, blk_b = a[i0:i1], b[j0:j1]
        oa, ob = re.search(r"<origin[^>]*>", blk_a).group(), re.search(r"<origin[^>]*>", blk_b).group()
        assert oa != ob
        # only the attribute values differ (missing rpy of visible_joint is inserted)
        assert _BLANK.sub(r"\1\2\3\3", ob).replace(' rpy=""', "") == _BLANK.sub(r"\1\2\3\3", oa).replace(' rpy=""', "")
        assert blk_a.replace(oa, "@") == blk_b.replace(ob, "@")
        a, b = a[:i0] + "@JOINT" + a[i1:], b[:j0] + "@JOINT" + b[j1:]
    # thermal_joint had no <origin>: one is inserted, indented like its siblings
    (i0, i1), (j0, j1) = _joint_block(a, "thermal_joint"), _joint_block(b, "thermal_joint")
    inserted = re.search(r'\n    <origin xyz="[^"]+" rpy="[^"]+"/>', b[j0:j1]).group()
    assert b[j0:j1].replace(inserted, "") == a[i0:i1]
    a, b = a[:i0] + a[i1:], b[:j0] + b[j1:]
    assert a == b
    # the merged file (its own axes and turned frames) reproduces the calibration in yourdfpy
    for pan, tilt in ANGLES:
        T = urdf_T(out, "thermal_optical", {"ptu_pan": pan, "ptu_tilt": tilt})
        assert np.abs(T - c.T_body_cam("thermal", pan, tilt)).max() < TOL
    assert np.abs(urdf_T(out, "visible_optical") - c.T_body_cam("visible")).max() < TOL


def test_merge_to_stdout_is_the_same_bytes(cal, tmp_path, capsysbinary):
    path, _ = cal
    src = tmp_path / "hand.urdf"
    src.write_bytes(HAND_URDF.encode())
    assert main(["export", str(path), "--format", "urdf", "--into", str(src), "--out", str(tmp_path / "m.urdf")]) == 0
    assert main(["export", str(path), "--format", "urdf", "--into", str(src)]) == 0
    assert capsysbinary.readouterr().out == (tmp_path / "m.urdf").read_bytes()


def test_merge_of_generated_urdf_keeps_origins(cal, tmp_path, capsys):
    """Merging a calibration into its own export changes nothing but (at most) the last digit."""
    path, c = cal
    gen = tmp_path / "gen.urdf"
    run_ok([path, "--format", "urdf", "--out", gen], capsys)
    run_ok([path, "--format", "urdf", "--into", gen, "--out", tmp_path / "again.urdf"], capsys)
    for pan, tilt in ANGLES[:2]:
        T = urdf_T(tmp_path / "again.urdf", "thermal_optical", {"ptu_pan_joint": pan, "ptu_tilt_joint": tilt})
        assert np.abs(T - c.T_body_cam("thermal", pan, tilt)).max() < TOL


@pytest.mark.parametrize("edit, words", [
    (lambda t: t.replace('<link name="thermal_optical"/>', "").replace("<child link=\"thermal_optical\"/>",
                                                                       "<child link=\"thermal_x\"/>"),
     ["no link 'thermal_optical'", "camera thermal", "add the link"]),
    (lambda t: t.replace('type="revolute">\n    <parent link="ptu_pan_link"/>', 'type="fixed">\n    <parent link='
                                                                               '"ptu_pan_link"/>'),
     ["1 moving joint(s)", "ptu_pan", "pan then tilt"]),
    (lambda t: t.replace("base_link", "hull_link"), ["no link 'base_link'", "body frame"]),
])
def test_merge_errors(cal, tmp_path, capsys, edit, words):
    path, _ = cal
    src = tmp_path / "hand.urdf"
    src.write_text(edit(HAND_URDF))
    run_error([path, "--format", "urdf", "--into", src, "--out", tmp_path / "m.urdf"], capsys, str(src), *words)
    assert not (tmp_path / "m.urdf").exists()


# --- tf2 -------------------------------------------------------------------------------------------------------------

def _stp_parser():
    p = argparse.ArgumentParser()
    for k in ("x", "y", "z", "qx", "qy", "qz", "qw", "roll", "pitch", "yaw"):
        p.add_argument(f"--{k}", type=float)
    p.add_argument("--frame-id")
    p.add_argument("--child-frame-id")
    return p


def _T_from_args(a):
    if a.qw is not None:
        return T_from_xyz_quat([a.x, a.y, a.z], [a.qx, a.qy, a.qz, a.qw])
    return T_from_xyz_rpy([a.x, a.y, a.z], [a.roll, a.pitch, a.yaw])


def _check_tree(edges, c):
    """Compose the static edges {(parent, child): T} with the URDF's joint transforms (T_body_pan Rz(pan) and
    T_pan_tilt Ry(tilt), what robot_state_publisher publishes) and compare with the calibration."""
    def get(parent, child):
        return edges[(parent, child)]

    T_vis = get("base_link", "visible_link") @ get("visible_link", "visible_optical")
    assert np.abs(T_vis - c.T_body_cam("visible")).max() < TOL
    assert not any(child in ("ptu_pan_link", "ptu_tilt_link") for _, child in edges)   # joints: not static
    chain = c.pan_tilts["ptu"]
    for pan, tilt in ANGLES:
        T = (chain.T_body_pan @ rot_z(pan) @ chain.T_pan_tilt @ rot_y(tilt)
             @ get("ptu_tilt_link", "thermal_link") @ get("thermal_link", "thermal_optical"))
        assert np.abs(T - c.T_body_cam("thermal", pan, tilt)).max() < TOL


@pytest.mark.parametrize("rotation", ["quat", "rpy"])
def test_tf2_command_lines_reproduce_transforms(cal, capsys, rotation):
    path, c = cal
    out, _ = run_ok([path, "--format", "tf2", "--rotation", rotation], capsys)
    assert "robot_state_publisher" in out and "joint states" in out
    edges = {}
    for line in out.splitlines():
        if line.startswith("ros2 run"):
            argv = shlex.split(line)
            assert argv[:4] == ["ros2", "run", "tf2_ros", "static_transform_publisher"] and argv[-1] == "&"
            assert ("--qx" in argv) == (rotation == "quat") and ("--roll" in argv) == (rotation == "rpy")
            a = _stp_parser().parse_args(argv[4:-1])
            edges[(a.frame_id, a.child_frame_id)] = _T_from_args(a)
    assert len(edges) == 4
    _check_tree(edges, c)


def test_tf2_folder_params_and_launch(cal, tmp_path, capsys):
    path, c = cal
    d = tmp_path / "tf"
    run_ok([path, "--format", "tf2", "--out", d], capsys)
    assert sorted(p.name for p in d.iterdir()) == ["static_transforms.launch.py", "static_transforms.sh",
                                                    "static_transforms.yaml"]
    params = yaml.safe_load((d / "static_transforms.yaml").read_text())
    edges = {}
    for entry in params.values():
        p = entry["ros__parameters"]
        t, r = p["translation"], p["rotation"]
        assert all(isinstance(v, float) for v in [*t.values(), *r.values()])
        edges[(p["frame_id"], p["child_frame_id"])] = T_from_xyz_quat([t["x"], t["y"], t["z"]],
                                                                      [r["x"], r["y"], r["z"], r["w"]])
    _check_tree(edges, c)
    # launch file: valid Python with generate_launch_description (run through launch's port in tests/test_ros2.py)
    tree = ast.parse((d / "static_transforms.launch.py").read_text())
    assert "generate_launch_description" in {f.name for f in tree.body if isinstance(f, ast.FunctionDef)}
    assert "tf2_ros::StaticTransformBroadcasterNode" in (d / "static_transforms.launch.py").read_text()
    # one part into one file
    run_ok([path, "--format", "tf2", "--part", "params", "--out", tmp_path / "p.yaml"], capsys)
    assert yaml.safe_load((tmp_path / "p.yaml").read_text()) == params


# --- camera_info, Kalibr, OpenCV ------------------------------------------------------------------------------------

def test_camera_info_stdout_and_files(cal, robot_file, tmp_path, capsys):
    path, c = cal
    robot = load_robot(robot_file)
    out, _ = run_ok([path, "--format", "camera_info"], capsys)
    docs = list(yaml.safe_load_all(out))
    assert [d["camera_name"] for d in docs] == list(c.cameras)      # the calibration's names, as the OpenCV export
    run_ok([path, "--format", "camera_info", "--out", tmp_path / "ci"], capsys)
    for name in c.cameras:
        m = load_camera_info(tmp_path / "ci" / f"{name}.yaml")
        ref = robot.cameras[name].intrinsics
        assert (m.width, m.height, m.name, m.distortion_model) == (ref.width, ref.height, name,
                                                                    ref.distortion_model)
        assert np.array_equal(m.K, ref.K) and np.array_equal(m.dist, ref.dist)
    out, _ = run_ok([path, "--format", "camera_info", "--camera", "thermal"], capsys)
    assert yaml.safe_load(out)["image_width"] == 320 and "---" not in out


@pytest.mark.parametrize("pan, tilt", [(None, None), (0.4, -0.3)])
def test_kalibr_camchain(cal, robot_file, capsys, pan, tilt):
    path, c = cal
    robot = load_robot(robot_file)
    argv = [path, "--format", "kalibr", "--drop-k3", "--rostopic", "visible=/cam/visible/image_raw"]
    if pan is not None:
        argv += ["--pan-rad", pan, "--tilt-rad", tilt]
    out, err = run_ok(argv, capsys)
    assert "k3" in err and "px" in err
    pan, tilt = pan or 0.0, tilt or 0.0
    assert f"pan {pan!r} rad, tilt {tilt!r} rad" in out
    chain = yaml.safe_load(out)
    assert list(chain) == ["cam0", "cam1"]
    for key, name in (("cam0", "thermal"), ("cam1", "visible")):
        cam, m = chain[key], robot.cameras[name].intrinsics
        assert cam["camera_model"] == "pinhole" and cam["distortion_model"] == "radtan"
        assert all(type(v) is float for v in cam["intrinsics"] + cam["distortion_coeffs"])
        assert all(type(v) is int for v in cam["resolution"] + cam["cam_overlaps"])
        assert cam["intrinsics"] == [m.fx, m.fy, m.cx, m.cy] and cam["resolution"] == [m.width, m.height]
        assert cam["distortion_coeffs"] == list(m.dist[:4])
    assert chain["cam1"]["rostopic"] == "/cam/visible/image_raw" and chain["cam0"]["rostopic"] == "/thermal/image_raw"
    assert "T_cn_cnm1" not in chain["cam0"]
    T = np.array(chain["cam1"]["T_cn_cnm1"])
    assert T.shape == (4, 4) and all(type(v) is float for v in T.ravel().tolist())
    # Kalibr's direction: maps cam0 (thermal) points into cam1 (visible)
    p_thermal = np.array([0.3, -0.2, 4.0, 1.0])
    p_body = c.T_body_cam("thermal", pan, tilt) @ p_thermal
    assert np.abs(T @ p_thermal - invert(c.T_body_cam("visible")) @ p_body).max() < TOL


def test_kalibr_refuses_lost_k3(cal, capsys):
    path, _ = cal
    run_error([path, "--format", "kalibr"], capsys, "camera visible", "k3", "px", "--drop-k3")


def test_opencv_filestorage(cal, robot_file, tmp_path, capsys):
    path, c = cal
    robot = load_robot(robot_file)
    run_ok([path, "--format", "opencv", "--out", tmp_path / "cv", "--pan-rad", "0.25", "--tilt-rad", "-0.5"], capsys)
    for name in c.cameras:
        fs = cv2.FileStorage(str(tmp_path / "cv" / f"{name}.yaml"), cv2.FILE_STORAGE_READ)
        assert fs.isOpened()
        m = robot.cameras[name].intrinsics
        assert np.array_equal(fs.getNode("camera_matrix").mat(), m.K)
        assert np.array_equal(fs.getNode("distortion_coefficients").mat().ravel(), m.dist)
        assert int(fs.getNode("image_width").real()) == m.width and fs.getNode("image_height").isInt()
        assert fs.getNode("camera_frame").string() == c.cameras[name].frame
        T = fs.getNode("T_body_cam").mat()
        assert np.abs(T - c.T_body_cam(name, 0.25, -0.5)).max() < 1e-15
        if name == "thermal":
            assert fs.getNode("tilt_rad").real() == -0.5
            assert np.array_equal(fs.getNode("T_pan_tilt").mat(), c.pan_tilts["ptu"].T_pan_tilt)
        fs.release()
    out, _ = run_ok([path, "--format", "opencv", "--camera", "visible"], capsys)
    assert out.startswith("%YAML:1.0\n---\n")


# --- JSON ------------------------------------------------------------------------------------------------------------

def test_json_covariances_in_rep103_order(cal, cov_visible, capsys):
    path, c = cal
    out, _ = run_ok([path, "--format", "json", "--pan-rad", "0.1", "--tilt-rad", "0.2"], capsys)
    doc = json.loads(out)
    assert doc["conventions"]["covariance_order"] == ["x", "y", "z", "rotX", "rotY", "rotZ"]
    vis, th = doc["cameras"]["visible"], doc["cameras"]["thermal"]
    assert np.array_equal(np.array(vis["covariance"]).reshape(6, 6), cov_visible)
    assert vis["covariance_source"].startswith("calibration")
    expected = np.diag(deviation_from_dict(c.cameras["thermal"].sigma) ** 2)
    assert np.array_equal(np.array(th["covariance"]).reshape(6, 6), expected)
    assert "diagonal" in th["covariance_source"]
    T = T_from_xyz_quat(th["T_body_cam"]["xyz_m"], th["T_body_cam"]["quat_xyzw"])
    assert np.abs(T - c.T_body_cam("thermal", 0.1, 0.2)).max() < 1e-12 and th["at"] == {"pan_rad": 0.1,
                                                                                        "tilt_rad": 0.2}
    assert vis["intrinsics"]["camera_matrix"]["data"][0] == 1201.3
    assert len(doc["captures"]["c001"]["visible"]["covariance"]) == 36
    chain = doc["pan_tilts"]["ptu"]
    T = T_from_xyz_quat(chain["T_body_pan"]["xyz_m"], chain["T_body_pan"]["quat_xyzw"])
    assert np.abs(T - c.pan_tilts["ptu"].T_body_pan).max() < 1e-12


# --- intrinsics source, errors -------------------------------------------------------------------------------------

def test_robot_flag_and_absolute_robot_file(bare_cal, robot_file, tmp_path, capsys):
    path, c = bare_cal
    out, _ = run_ok([path, "--format", "camera_info", "--camera", "visible", "--robot", robot_file], capsys)
    assert yaml.safe_load(out)["image_width"] == 1278
    c2 = Calibration(**{**c.__dict__, "robot_file": str(robot_file)})
    p2 = tmp_path / "abs" / "calibration.yaml"
    write_calibration(p2, c2, command="test")
    out, _ = run_ok([p2, "--format", "camera_info", "--camera", "thermal"], capsys)
    assert yaml.safe_load(out)["image_width"] == 320


def test_errors(cal, bare_cal, tmp_path, capsys):
    path, _ = cal
    bare, _ = bare_cal
    run_error([path, "--format", "urdf", "--camera", "lidar"], capsys, "no camera 'lidar'", "visible, thermal")
    run_error([bare, "--format", "opencv"], capsys, "no intrinsics available", "--robot robots/roaz2.yaml")
    run_error([bare, "--format", "kalibr", "--robot", tmp_path / "nope.yaml"], capsys, "not found", "--robot")
    run_error([path, "--format", "json", "--out", path], capsys, "calibration file itself")
    run_error([path, "--format", "camera_info", "--out", tmp_path / "x.yaml"], capsys, "one --camera NAME")
    run_error([path, "--format", "tf2", "--pan-rad", "0.1"], capsys, "both angles")
    run_error([path, "--format", "urdf", "--pan-rad", "0.1"], capsys, "does not apply")
    run_error([path, "--format", "urdf", "--into", tmp_path / "missing.urdf"], capsys, "missing.urdf", "cannot read")
    hand = tmp_path / "hand.urdf"
    hand.write_text(HAND_URDF)
    run_error([path, "--format", "urdf", "--into", hand, "--joint", "thermal=nope"], capsys, "joint 'nope'",
              "candidates: ptu_mount, thermal_joint, thermal_optical_joint")
    no_joints = tmp_path / "empty.urdf"
    no_joints.write_text('<?xml version="1.0"?>\n<robot name="roaz2">\n  <link name="base_link"/>\n</robot>\n')
    run_error([path, "--format", "urdf", "--into", no_joints], capsys, "no link 'visible_optical'", "fixed joint")
    assert yaml.safe_load(path.read_text())["robot"] == "roaz2"  # the calibration is untouched


def test_merge_near_nominal_moves_origins_by_the_calibration_change_only(tmp_path, capsys):
    """A calibration 1 mm / 1 mrad off the file's own head (axes 0 0 -1 and 0 -1 0, turned frames) moves each
    origin by about that much: the equivalent solutions (turn about / slide along a joint axis) are fitted to the
    file, so meshes on the pan and tilt links stay put."""
    import yourdfpy

    from lasercal.geometry.pose import perturb

    src = tmp_path / "hand.urdf"
    src.write_text(HAND_URDF.replace("<child link=\"thermal_link\"/>\n  </joint>",
                            "<child link=\"thermal_link\"/>\n    <origin xyz=\"0.06 0 0.04\"/>\n  </joint>"))
    u = yourdfpy.URDF.load(str(src), build_scene_graph=True, load_meshes=False)
    u.update_cfg({"ptu_pan": 0.0, "ptu_tilt": 0.0})
    M_p = T_from_R_t(np.diag([1.0, -1.0, -1.0]) @ Rotation.from_rotvec([0, 0, 0.3]).as_matrix(), np.zeros(3))
    M_t = T_from_R_t(np.diag([-1.0, -1.0, 1.0]), np.zeros(3))  # maps e_y to -e_y
    T_body_pan = u.get_transform("ptu_pan_link", "base_link") @ M_p  # M_p e_z = -e_z (and an arbitrary turn)
    T_pan_tilt = invert(M_p) @ u.get_transform("ptu_tilt_link", "ptu_pan_link") @ M_t
    T_tilt_cam = invert(M_t) @ u.get_transform("thermal_optical", "ptu_tilt_link")
    rng = np.random.default_rng(8)
    d = lambda: np.r_[rng.normal(scale=1e-3, size=3), rng.normal(scale=1e-3, size=3)]  # noqa: E731
    chain = PanTiltChain(perturb(T_body_pan, d()), perturb(T_pan_tilt, d()), perturb(T_tilt_cam, d()))
    c = Calibration(robot="roaz2", body_frame="base_link", generated={}, T_body_scan=np.eye(4), T_body_scan_rms_m=0.0,
                    cameras={"visible": CameraResult("visible_optical", "body",
                                                     perturb(u.get_transform("visible_optical", "base_link"), d())),
                             "thermal": CameraResult("thermal_optical", "ptu", None)},
                    pan_tilts={"ptu": chain})
    path = tmp_path / "cal" / "calibration.yaml"
    write_calibration(path, c, command="test")
    _, err = run_ok([path, "--format", "urdf", "--into", src, "--out", tmp_path / "m.urdf"], capsys)
    moved = dict((m[0], (float(m[1]), float(m[2])))
                 for m in re.findall(r"joint (\S+): origin moved ([\d.]+) mm, ([\d.]+) mrad", err))
    assert set(moved) == {"ptu_pan", "ptu_tilt", "thermal_joint", "visible_joint"}
    assert all(mm < 8 and mrad < 8 for mm, mrad in moved.values()), moved
    for pan, tilt in ANGLES:
        T = urdf_T(tmp_path / "m.urdf", "thermal_optical", {"ptu_pan": pan, "ptu_tilt": tilt})
        assert np.abs(T - c.T_body_cam("thermal", pan, tilt)).max() < TOL


def test_merge_joint_override(cal, tmp_path, capsys):
    """--joint CAMERA=JOINT puts the camera's calibration on another fixed joint of its path."""
    path, c = cal
    src = tmp_path / "hand.urdf"
    src.write_text(HAND_URDF)
    _, err = run_ok([path, "--format", "urdf", "--into", src, "--joint", "thermal=ptu_mount", "--out",
                     tmp_path / "m.urdf"], capsys)
    assert "joint ptu_mount:" in err and "joint thermal_joint" not in err
    for pan, tilt in ANGLES[:3]:
        T = urdf_T(tmp_path / "m.urdf", "thermal_optical", {"ptu_pan": pan, "ptu_tilt": tilt})
        assert np.abs(T - c.T_body_cam("thermal", pan, tilt)).max() < TOL


# --- the library call behind the command --------------------------------------------------------------------------

def _without_time(data: bytes) -> bytes:
    """The content with the export time blanked (the two renders may fall in different seconds)."""
    return re.sub(rb"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ", b"TIME", data)


@pytest.mark.parametrize("argv, names", [
    (["--format", "tf2"], ["static_transforms.launch.py", "static_transforms.sh", "static_transforms.yaml"]),
    (["--format", "camera_info"], ["thermal.yaml", "visible.yaml"]),
    (["--format", "json"], None),
])
def test_render_export_is_what_the_command_writes(cal, tmp_path, capsys, argv, names):
    """render_export gives the command's files as bytes, writes nothing, and stamps the command line it is given."""
    from lasercal.export.render import ExportOptions, render_export

    path, _ = cal
    out = tmp_path / ("folder" if names else "export.json")
    run_ok([path, *argv, "--out", out], capsys)
    before = sorted(p.name for p in tmp_path.rglob("*"))
    fmt = argv[1]
    command = f"lasercal export {path} --format {fmt} --out {out}"
    rendered = render_export(path, ExportOptions(format=fmt), out=out, command=command)
    assert sorted(p.name for p in tmp_path.rglob("*")) == before           # nothing written
    assert rendered.folder == bool(names)
    if names:
        assert sorted(rendered.files) == names
        for name, content in rendered.files.items():
            assert _without_time(content) == _without_time((out / name).read_bytes()), name
    else:
        assert list(rendered.files) == [""]
        assert _without_time(rendered.files[""]) == _without_time(out.read_bytes())
        assert json.loads(rendered.files[""])["exported"]["command"] == command
    # the command's own files name the command that ran, with its arguments
    written = (out / names[0]).read_text() if names else out.read_text()
    assert f"export {path} --format {fmt} --out {out}" in written


def test_render_export_refuses_options_of_another_format(cal):
    from lasercal.errors import InputError
    from lasercal.export.render import ExportOptions, render_export

    path, _ = cal
    with pytest.raises(InputError, match="--part does not apply to --format json"):
        render_export(path, ExportOptions(format="json", part="cmd"))
