"""The robot stack's formats in and out: intrinsics from OpenCV FileStorage, Kalibr, mrcal and camera_info; the
mrcal, Autoware and CloudCompare exports read back by their consumers; camera_name the same across exports.

Consumers: mrcal itself (Debian python3-mrcal, in the system Python /usr/bin/python3: run in a subprocess, installed
by the test when missing, skipped with the reason otherwise) projecting like OpenCV to 1e-3 px; ROS's
camera_calibration_parsers (Debian python3-camera-calibration-parsers, same way); cv2.FileStorage; the xacro package
evaluating an Autoware-style sensor kit description with ``xacro.load_yaml``; open3d reading the PLY files. Each test
prints its largest deviation from ``lasercal pose`` or from the intrinsics it started from.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from lasercal.errors import InputError, ValidationError
from lasercal.geometry.camera import CameraModel
from lasercal.geometry.pose import T_from_xyz_rpy, invert, transform_points
from lasercal.model import load_robot
from lasercal.model.intrinsics_files import read_intrinsics

from test_export import cal, cov_visible, robot_file, run_error, run_ok  # noqa: F401  (fixtures)

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
import debpkg  # noqa: E402  (tools/debpkg.py)

PX_TOL = 1e-3


def _same_intrinsics(a: CameraModel, b: CameraModel, rtol=0.0):
    assert (a.width, a.height, a.distortion_model) == (b.width, b.height, b.distortion_model)
    assert np.allclose(a.K, b.K, rtol=rtol, atol=0) and np.allclose(a.dist, b.dist, rtol=rtol, atol=1e-300)


def _robot_with(robot_file, camera: str, spec: str):  # noqa: F811
    """The robot file with ``camera``'s ``intrinsics:`` replaced by ``spec`` (written beside it)."""
    data = yaml.safe_load(robot_file.read_text())
    data["cameras"][camera]["intrinsics"] = spec
    out = robot_file.parent / f"robot_{camera}.yaml"
    out.write_text(yaml.safe_dump(data, sort_keys=False))
    return load_robot(out)


def _project_grid(model: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    """Points in the optical frame that fill the image (and a margin), and their OpenCV pixels."""
    u, v = np.meshgrid(np.linspace(0, model.width - 1, 9), np.linspace(0, model.height - 1, 7))
    p = model.unproject(np.column_stack([u.ravel(), v.ravel()])) * 4.0     # rays with z = 1, 4 m away
    return p, model.project(p)


# --- intrinsics readers ---------------------------------------------------------------------------------------------

def test_opencv_export_is_accepted_as_intrinsics(cal, robot_file, tmp_path, capsys):  # noqa: F811
    path, _ = cal
    robot = load_robot(robot_file)
    for cam in ("thermal", "visible"):
        out = robot_file.parent / f"{cam}_opencv.yaml"
        run_ok([path, "--format", "opencv", "--camera", cam, "--out", out], capsys)
        assert out.read_text().startswith("%YAML:1.0")        # what yaml.safe_load refused ("line 1")
        back = _robot_with(robot_file, cam, out.name).cameras[cam].intrinsics
        _same_intrinsics(back, robot.cameras[cam].intrinsics)
        assert back.name == cam


@pytest.mark.parametrize("ext", ["xml", "yml"])
def test_opencv_filestorage_camelcase_and_xml(tmp_path, ext):
    K = np.array([[812.5, 0, 330.25], [0, 811.0, 241.75], [0, 0, 1]])
    D = np.array([[-0.21, 0.11, 0.0005, -0.0004]])            # 4 coefficients: plumb_bob with k3 = 0
    path = tmp_path / f"out_camera_data.{ext}"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_Width", 640)
    fs.write("image_Height", 480)
    fs.write("Camera_Matrix", K)
    fs.write("Distortion_Coefficients", D)
    fs.release()
    _, m = read_intrinsics(str(path))
    assert (m.width, m.height, m.distortion_model) == (640, 480, "plumb_bob")
    assert np.array_equal(m.K, K) and np.array_equal(m.dist, [*D.ravel(), 0.0])


def test_opencv_fisheye(tmp_path):
    path = tmp_path / "fisheye.yaml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 1280)
    fs.write("image_height", 960)
    fs.write("fisheye_model", 1)
    fs.write("camera_matrix", np.array([[400.0, 0, 640], [0, 400, 480], [0, 0, 1]]))
    fs.write("distortion_coefficients", np.array([[0.01, -0.002, 0.0003, -0.00004]]))
    fs.release()
    _, m = read_intrinsics(str(path))
    assert m.distortion_model == "equidistant" and m.dist.size == 4


def test_kalibr_camchain_is_accepted_as_intrinsics(cal, robot_file, capsys):  # noqa: F811
    path, _ = cal
    robot = load_robot(robot_file)
    chain = robot_file.parent / "camchain.yaml"
    run_ok([path, "--format", "kalibr", "--drop-k3", "--out", chain], capsys)
    data = yaml.safe_load(chain.read_text())
    assert list(data) == ["cam0", "cam1"]
    for cam_key, cam in zip(("cam0", "cam1"), ("thermal", "visible")):
        back = _robot_with(robot_file, cam, f"camchain.yaml#{cam_key}").cameras[cam].intrinsics
        want = robot.cameras[cam].intrinsics
        assert np.array_equal(back.K, want.K) and np.array_equal(back.dist[:4], want.dist[:4]) and back.dist[4] == 0
    with pytest.raises(ValidationError, match="name one"):
        read_intrinsics(str(chain))
    with pytest.raises(ValidationError, match="no camera 'cam7'"):
        read_intrinsics(f"{chain}#cam7")
    data["cam0"]["resolution"] = [320.0, 240]                 # Kalibr's ConfigReader wants ints
    chain.write_text(yaml.safe_dump(data))
    with pytest.raises(ValidationError, match="cam0.resolution"):
        read_intrinsics(f"{chain}#cam0")


def test_intrinsics_errors_name_the_file(robot_file, tmp_path):  # noqa: F811
    bad = robot_file.parent / "bad.cameramodel"
    bad.write_text("{'lensmodel': 'LENSMODEL_CAHVOR', 'intrinsics': [1, 2, 3, 4], 'imagersize': [10, 10]}")
    with pytest.raises(ValidationError, match="bad.cameramodel.*lensmodel.*no camera_info equivalent"):
        _robot_with(robot_file, "thermal", "bad.cameramodel")
    with pytest.raises(InputError, match="nope.yaml not found"):
        _robot_with(robot_file, "thermal", "nope.yaml#cam0")


# --- mrcal ----------------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def system_mrcal():
    try:
        python, seconds = debpkg.ensure("mrcal")
    except debpkg.PackageUnavailable as exc:
        pytest.skip(f"mrcal (Debian python3-mrcal) unavailable: {exc}")
    if seconds:
        print(f"installed python3-mrcal in {seconds:.0f} s")
    return python


MRCAL_PROBE = textwrap.dedent("""
    import json, sys
    import numpy as np
    import mrcal
    args = json.loads(sys.stdin.read())
    m = mrcal.cameramodel(args["model"])
    lensmodel, intrinsics = m.intrinsics()
    p_cam = np.array(args["p_cam"])
    p_body = np.array(args["p_body"])
    out = {"lensmodel": lensmodel, "imagersize": [int(v) for v in m.imagersize()],
           "uv_cam": mrcal.project(p_cam, lensmodel, intrinsics).tolist(),
           "uv_body": mrcal.project(mrcal.transform_point_rt(m.extrinsics_rt_fromref(), p_body), lensmodel,
                                    intrinsics).tolist(),
           "Rt_toref": m.extrinsics_Rt_toref().tolist(), "version": getattr(mrcal, "__version__", "?")}
    if args.get("write"):
        m.write(args["write"])
    print(json.dumps(out))
""")


def _mrcal(python, model, p_cam, p_body, write=None) -> dict:
    r = subprocess.run([python, "-c", MRCAL_PROBE], input=json.dumps(
        {"model": str(model), "p_cam": p_cam.tolist(), "p_body": p_body.tolist(), "write": str(write or "")}),
        capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


@pytest.mark.parametrize("camera, pan_tilt", [("thermal", (0.37, -0.21)), ("visible", None)])
def test_mrcal_reads_the_export_and_projects_like_opencv(cal, robot_file, tmp_path, capsys, system_mrcal,  # noqa
                                                         camera, pan_tilt):
    path, c = cal
    model = load_robot(robot_file).cameras[camera].intrinsics
    out = tmp_path / f"{camera}.cameramodel"
    angles = ["--pan-rad", str(pan_tilt[0]), "--tilt-rad", str(pan_tilt[1])] if pan_tilt else []
    run_ok([path, "--format", "mrcal", "--camera", camera, "--out", out, *angles], capsys)
    T_body_cam = c.T_body_cam(camera, *(pan_tilt or (0.0, 0.0)))
    p_cam, uv_cv = _project_grid(model)
    p_body = transform_points(T_body_cam, p_cam)
    rewritten = tmp_path / f"{camera}_by_mrcal.cameramodel"
    got = _mrcal(system_mrcal, out, p_cam, p_body, write=rewritten)
    assert got["lensmodel"] == "LENSMODEL_OPENCV5" and got["imagersize"] == [model.width, model.height]
    d_cam = float(np.abs(np.array(got["uv_cam"]) - uv_cv).max())
    d_body = float(np.abs(np.array(got["uv_body"]) - uv_cv).max())
    Rt = np.array(got["Rt_toref"])                              # (4, 3): R then t of T_body_cam
    d_pose = float(max(np.abs(Rt[:3] - T_body_cam[:3, :3]).max(), np.abs(Rt[3] - T_body_cam[:3, 3]).max()))
    print(f"mrcal {got['version']} {camera}: projection vs OpenCV {d_cam:.1e} px (camera frame), {d_body:.1e} px "
          f"(body points through the extrinsics); extrinsics vs lasercal pose {d_pose:.1e}")
    assert d_cam < PX_TOL and d_body < PX_TOL and d_pose < 1e-9
    # what mrcal writes, lasercal reads as intrinsics
    _, back = read_intrinsics(str(rewritten))
    assert float(np.abs(back.project(p_cam) - uv_cv).max()) < PX_TOL


def test_mrcal_export_refuses_what_mrcal_cannot_hold(cal, capsys):  # noqa: F811
    path, _ = cal
    run_error([path, "--format", "mrcal"], capsys, "one camera", "--camera NAME")


def test_cameramodel_is_accepted_as_intrinsics(cal, robot_file, capsys):  # noqa: F811
    path, _ = cal
    robot = load_robot(robot_file)
    out = robot_file.parent / "visible.cameramodel"
    run_ok([path, "--format", "mrcal", "--camera", "visible", "--out", out], capsys)
    _same_intrinsics(_robot_with(robot_file, "visible", out.name).cameras["visible"].intrinsics,
                     robot.cameras["visible"].intrinsics)
    # mrcal's other lens models that camera_info has: OPENCV8 (rational) and PINHOLE
    rat = robot_file.parent / "rat.cameramodel"
    rat.write_text("# mrcal\n{\n 'lensmodel': 'LENSMODEL_OPENCV8',\n 'intrinsics': [500, 501, 320, 240, -0.1, 0.01, 0, "
                   "0, 0.001, 0.2, 0.01, 0.002],\n 'extrinsics': [0, 0, 0, 0, 0, 0],\n 'imagersize': [640, 480]\n}\n")
    _, m = read_intrinsics(str(rat))
    assert m.distortion_model == "rational_polynomial" and m.dist.size == 8


# --- camera_info through ROS's own parser, camera_name across exports -----------------------------------------------

@pytest.fixture(scope="module")
def system_parsers():
    try:
        python, _ = debpkg.ensure("camera_calibration_parsers")
    except debpkg.PackageUnavailable as exc:
        pytest.skip(f"camera_calibration_parsers (Debian python3-camera-calibration-parsers) unavailable: {exc}")
    return python


def test_camera_name_is_the_same_in_camera_info_and_opencv(cal, robot_file, tmp_path, capsys):  # noqa: F811
    path, _ = cal
    run_ok([path, "--format", "camera_info", "--out", tmp_path / "ci"], capsys)
    run_ok([path, "--format", "opencv", "--out", tmp_path / "cv"], capsys)
    for cam in ("thermal", "visible"):
        info = yaml.safe_load((tmp_path / "ci" / f"{cam}.yaml").read_text())
        fs = cv2.FileStorage(str(tmp_path / "cv" / f"{cam}.yaml"), cv2.FILE_STORAGE_READ)
        assert info["camera_name"] == fs.getNode("camera_name").string() == cam
        fs.release()


def test_camera_calibration_parsers_reads_camera_info(cal, robot_file, tmp_path, capsys, system_parsers):  # noqa
    path, _ = cal
    run_ok([path, "--format", "camera_info", "--out", tmp_path / "ci"], capsys)
    robot = load_robot(robot_file)
    probe = ("import json, sys, camera_calibration_parsers as c\n"
             "name, info = c.readCalibration(sys.argv[1])\n"
             "print(json.dumps({'name': name, 'K': list(info.K), 'D': list(info.D), 'w': info.width, "
             "'h': info.height, 'model': info.distortion_model}))\n")
    for cam in ("thermal", "visible"):
        r = subprocess.run([system_parsers, "-c", probe, str(tmp_path / "ci" / f"{cam}.yaml")], capture_output=True,
                           text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        got = json.loads(r.stdout)
        m = robot.cameras[cam].intrinsics
        assert got["name"] == cam and (got["w"], got["h"], got["model"]) == (m.width, m.height, m.distortion_model)
        assert np.array_equal(got["K"], m.K.ravel()) and np.array_equal(got["D"], m.dist)


# --- Autoware -------------------------------------------------------------------------------------------------------

SENSOR_KIT_XACRO = """<?xml version="1.0"?>
<robot xmlns:xacro="http://www.ros.org/wiki/xacro" name="sensor_kit">
  <!-- as Autoware's sensor_kit_description reads sensor_kit_calibration.yaml -->
  <xacro:property name="calibration" value="${xacro.load_yaml('CALIB')}"/>
  <xacro:property name="c" value="${calibration['base_link']}"/>
  <link name="base_link"/>
  <link name="thermal_link"/>
  <link name="visible_link"/>
  <joint name="thermal_joint" type="fixed">
    <parent link="base_link"/><child link="thermal_link"/>
    <origin xyz="${c['thermal_link']['x']} ${c['thermal_link']['y']} ${c['thermal_link']['z']}"
            rpy="${c['thermal_link']['roll']} ${c['thermal_link']['pitch']} ${c['thermal_link']['yaw']}"/>
  </joint>
  <joint name="visible_joint" type="fixed">
    <parent link="base_link"/><child link="visible_link"/>
    <origin xyz="${c['visible_link']['x']} ${c['visible_link']['y']} ${c['visible_link']['z']}"
            rpy="${c['visible_link']['roll']} ${c['visible_link']['pitch']} ${c['visible_link']['yaw']}"/>
  </joint>
</robot>
"""


def test_autoware_calibration_through_xacro(cal, tmp_path, capsys):  # noqa: F811
    import yourdfpy

    xacro = pytest.importorskip("xacro")
    path, c = cal
    out = tmp_path / "sensor_kit_calibration.yaml"
    pan, tilt = 0.37, -0.21
    run_ok([path, "--format", "autoware", "--pan-rad", str(pan), "--tilt-rad", str(tilt), "--out", out], capsys)
    data = yaml.safe_load(out.read_text())
    assert list(data) == ["base_link"] and set(data["base_link"]) == {"thermal_link", "visible_link"}
    assert all(set(v) == {"x", "y", "z", "roll", "pitch", "yaw"} for v in data["base_link"].values())
    xacro_file = tmp_path / "sensor_kit.xacro"
    xacro_file.write_text(SENSOR_KIT_XACRO.replace("CALIB", str(out)))
    (tmp_path / "kit.urdf").write_text(xacro.process_file(str(xacro_file)).toprettyxml(indent="  "))
    u = yourdfpy.URDF.load(str(tmp_path / "kit.urdf"), build_scene_graph=True, load_meshes=False)
    T_link_optical = T_from_xyz_rpy([0, 0, 0], [-np.pi / 2, 0, -np.pi / 2])
    worst = 0.0
    for cam, angles in (("thermal", (pan, tilt)), ("visible", (0.0, 0.0))):
        T = u.get_transform(f"{cam}_link", "base_link") @ T_link_optical
        worst = max(worst, float(np.abs(T - c.T_body_cam(cam, *angles)).max()))
    print(f"autoware through xacro.load_yaml: max deviation from lasercal pose {worst:.1e}")
    assert worst < 1e-9


# --- CloudCompare ---------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def demo_out(tmp_path_factory):
    from demo_output import calibrated_demo

    return calibrated_demo(tmp_path_factory)


@pytest.mark.slow
def test_cloudcompare_export_of_a_real_calibration(demo_out, tmp_path, capsys):
    import open3d as o3d

    from lasercal.model import load_calibration
    from lasercal.model.details import load_details

    cal_path = demo_out / "calibration.yaml"
    d = tmp_path / "cc"
    run_ok([cal_path, "--format", "cloudcompare", "--out", d], capsys)
    calib, details = load_calibration(cal_path), load_details(demo_out / "calibration_details.json")
    assert sorted(p.name for p in d.iterdir()) == sorted(
        ["T_body_scan.txt", "targets.ply", "targets.csv", "fiducials.ply", "frustums.ply", "README.txt"])
    M = np.loadtxt(d / "T_body_scan.txt")                   # 4 rows of 4 numbers, as CloudCompare loads them
    assert M.shape == (4, 4) and np.abs(M - calib.T_body_scan).max() == 0.0
    pts = np.asarray(o3d.io.read_point_cloud(str(d / "targets.ply")).points)
    want = np.array([t.xyz_body for t in details.targets.values()])
    assert pts.shape == want.shape and np.abs(pts - want).max() < 1e-12
    fids = np.asarray(o3d.io.read_point_cloud(str(d / "fiducials.ply")).points)
    assert len(fids) == len(details.scan.fiducials)
    mesh = o3d.io.read_triangle_mesh(str(d / "frustums.ply"))
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    n_frustums = len(V) // 5
    assert len(F) == 4 * n_frustums and n_frustums == 1 + 1 + sum("thermal" in c for c in calib.captures.values())
    apexes = V[::5]
    for cam in calib.cameras:
        assert min(np.abs(apexes - calib.T_body_cam(cam, 0.0, 0.0)[:3, 3]).max(axis=1)) < 1e-12
    csv = (d / "targets.csv").read_text().splitlines()
    assert csv[0] == "id,x,y,z,sx,sy,sz" and len(csv) == len(want) + 1


def test_cloudcompare_needs_a_folder_and_details(cal, tmp_path, capsys):  # noqa: F811
    path, _ = cal
    run_error([path, "--format", "cloudcompare"], capsys, "writes a folder")
    run_error([path, "--format", "cloudcompare", "--out", tmp_path / "cc"], capsys, "details", "lasercal calibrate")


def test_rigid_frustum_geometry():
    from lasercal.export.cloudcompare import frustum

    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    T = T_from_xyz_rpy([1, 2, 3], [0.1, -0.2, 0.3])
    V, F = frustum(T, K, 640, 480, depth_m=2.0)
    p_cam = transform_points(invert(T), V)
    assert np.allclose(p_cam[0], 0) and np.allclose(p_cam[1:, 2], 2.0)
    uv = p_cam[1:, :2] / p_cam[1:, 2:] * 500.0 + [319.5, 239.5]
    assert np.allclose(uv, [[-0.5, -0.5], [639.5, -0.5], [639.5, 479.5], [-0.5, 479.5]])
    assert len(F) == 4
