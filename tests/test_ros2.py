"""ROS 2 bring-up: every file read back the way ROS 2 would, the frames identical to the URDF's, the chain equal to
``lasercal pose``.

ROS 2 itself does not install here (not on PyPI, not in Debian), so its consumers are ports (tests/ros2_ports.py:
tf2_ros' static_transform_publisher argument parser, the composable StaticTransformBroadcasterNode's parameters,
launch / launch_ros for the launch files). The URDF goes through urdfdom's own checker ``check_urdf`` (Debian
liburdfdom-tools, installed by the test when missing, skipped with the reason otherwise) and yourdfpy for its
kinematics. Each test prints its largest deviation from the calibration (the figures of the issue's closing note).
"""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from lasercal.geometry.pose import T_from_xyz_quat

from ros2_ports import PortError, run_launch_file, static_broadcaster_node, static_transform_publisher_args
from test_export import ANGLES, cal, cov_visible, robot_file, run_error, run_ok  # noqa: F401  (fixtures)

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
import debpkg  # noqa: E402  (tools/debpkg.py)

TOL = 1e-9


def _urdf(path):
    import yourdfpy

    return yourdfpy.URDF.load(str(path), build_scene_graph=True, load_meshes=False)


def _edge(d) -> tuple[tuple[str, str], np.ndarray]:
    return (d["frame_id"], d["child_frame_id"]), T_from_xyz_quat(d["translation"], d["quat_xyzw"])


def _check_against_urdf(edges: dict, urdf, c, angles=None) -> float:
    """Every static edge is a transform of the URDF between the same two frames (at ``angles`` for the joints);
    returns the largest element deviation."""
    links = {link.name for link in urdf.robot.links}
    worst = 0.0
    for (parent, child), T in edges.items():
        assert parent in links and child in links, (parent, child, sorted(links))
        if angles is not None:
            urdf.update_cfg({"ptu_pan_joint": angles[0], "ptu_tilt_joint": angles[1]})
        worst = max(worst, float(np.abs(urdf.get_transform(child, parent) - T).max()))
    return worst


def _chain_from_edges(edges, c, pan, tilt, joints_static: bool):
    chain = c.pan_tilts["ptu"]
    if joints_static:
        T = edges[("base_link", "ptu_pan_link")] @ edges[("ptu_pan_link", "ptu_tilt_link")]
    else:
        from lasercal.geometry.pose import rot_y, rot_z

        T = chain.T_body_pan @ rot_z(pan) @ chain.T_pan_tilt @ rot_y(tilt)
    return T @ edges[("ptu_tilt_link", "thermal_link")] @ edges[("thermal_link", "thermal_optical")]


# --- tf2: command lines, parameters file, launch file ---------------------------------------------------------------

@pytest.mark.parametrize("rotation", ["quat", "rpy"])
def test_static_transform_publisher_lines_parse_and_match_the_urdf(cal, tmp_path, capsys, rotation):  # noqa: F811
    path, c = cal
    run_ok([path, "--format", "urdf", "--out", tmp_path / "robot.urdf"], capsys)
    out, _ = run_ok([path, "--format", "tf2", "--rotation", rotation], capsys)
    edges = dict(_edge(static_transform_publisher_args(shlex.split(line)[4:-1]))
                 for line in out.splitlines() if line.startswith("ros2 run tf2_ros static_transform_publisher"))
    assert len(edges) == 4
    u = _urdf(tmp_path / "robot.urdf")
    worst = _check_against_urdf(edges, u, c)
    for pan, tilt in ANGLES:
        worst = max(worst, float(np.abs(_chain_from_edges(edges, c, pan, tilt, False)
                                        - c.T_body_cam("thermal", pan, tilt)).max()))
    print(f"tf2 {rotation} command lines vs URDF and lasercal pose: max deviation {worst:.1e}")
    assert worst < TOL


def test_static_transforms_at_fixed_angles(cal, tmp_path, capsys):  # noqa: F811
    path, c = cal
    pan, tilt = 0.37, -0.21
    run_ok([path, "--format", "urdf", "--out", tmp_path / "robot.urdf"], capsys)
    out, _ = run_ok([path, "--format", "tf2", "--pan-rad", str(pan), "--tilt-rad", str(tilt)], capsys)
    assert "FIXED angles" in out
    edges = dict(_edge(static_transform_publisher_args(shlex.split(line)[4:-1]))
                 for line in out.splitlines() if line.startswith("ros2 run"))
    assert len(edges) == 6
    worst = _check_against_urdf(edges, _urdf(tmp_path / "robot.urdf"), c, (pan, tilt))
    worst = max(worst, float(np.abs(_chain_from_edges(edges, c, pan, tilt, True)
                                    - c.T_body_cam("thermal", pan, tilt)).max()))
    print(f"tf2 at fixed angles vs URDF and lasercal pose: max deviation {worst:.1e}")
    assert worst < TOL


def test_params_file_runs_through_its_launch_file(cal, tmp_path, capsys):  # noqa: F811
    """The parameters file's usage line is a launch of the composable broadcaster; each component publishes the
    URDF's transform between the same frames. The old usage line (static_transform_publisher --params-file) fails
    in the port as it does in ROS 2."""
    path, c = cal
    d = tmp_path / "tf"
    run_ok([path, "--format", "tf2", "--out", d], capsys)
    run_ok([path, "--format", "urdf", "--out", tmp_path / "robot.urdf"], capsys)
    params_text = (d / "static_transforms.yaml").read_text()
    usage = [line for line in params_text.splitlines() if "ros2 launch" in line]
    assert usage and "./static_transforms.launch.py" in usage[0]
    with pytest.raises(PortError, match="Frame id must not be empty"):
        static_transform_publisher_args([])     # `--ros-args --params-file F`: rclcpp strips them, nothing is left
    nodes = run_launch_file(d / "static_transforms.launch.py")
    container = [n for n in nodes if n.executable == "component_container"]
    components = [n for n in nodes if n.plugin is not None]
    assert len(container) == 1 and container[0].package == "rclcpp_components"
    assert {(n.package, n.plugin) for n in components} == {("tf2_ros", "tf2_ros::StaticTransformBroadcasterNode")}
    assert sorted(n.name for n in components) == sorted(yaml.safe_load(params_text))
    edges = dict(_edge(static_broadcaster_node(n.parameters)) for n in components)
    worst = _check_against_urdf(edges, _urdf(tmp_path / "robot.urdf"), c)
    print(f"tf2 parameters through the composable broadcaster vs URDF: max deviation {worst:.1e}")
    assert worst < TOL
    # another parameters file through the launch argument
    other = tmp_path / "other.yaml"
    entry = yaml.safe_load(params_text)
    name = next(iter(entry))
    other.write_text(yaml.safe_dump({name: entry[name]}))
    assert [n.name for n in run_launch_file(d / "static_transforms.launch.py", {"params_file": str(other)})
            if n.plugin] == [name]


def test_port_refuses_what_ros2_refuses():
    with pytest.raises(PortError, match="both quaternion and Euler"):
        static_transform_publisher_args(["--qx", "0", "--roll", "0", "--frame-id", "a", "--child-frame-id", "b"])
    old = static_transform_publisher_args(["1", "2", "3", "0.3", "0", "0", "a", "b"])   # x y z yaw pitch roll
    assert np.allclose(old["quat_xyzw"], [0, 0, np.sin(0.15), np.cos(0.15)])
    with pytest.raises(PortError, match="invalid type"):
        static_broadcaster_node({"translation.x": 1, "frame_id": "a", "child_frame_id": "b"})


# --- ros2: URDF + robot_state_publisher bring-up --------------------------------------------------------------------

def _bringup(cal, tmp_path, capsys, *flags):  # noqa: F811
    path, c = cal
    d = tmp_path / "bringup"
    run_ok([path, "--format", "ros2", "--out", d, *flags], capsys)
    return d, c


def test_bringup_starts_robot_state_publisher_with_the_urdf(cal, tmp_path, capsys):  # noqa: F811
    d, c = _bringup(cal, tmp_path, capsys, "--pan-rad", "0.37", "--tilt-rad", "-0.21")
    assert sorted(p.name for p in d.iterdir()) == ["bringup.launch.py", "roaz2.urdf"]
    urdf_text = (d / "roaz2.urdf").read_text()
    worst = 0.0
    for overrides, angles in (({}, (0.37, -0.21)), ({"ptu_pan_rad": "-1.9", "ptu_tilt_rad": "1.05"}, (-1.9, 1.05))):
        nodes = {n.executable: n for n in run_launch_file(d / "bringup.launch.py", overrides)}
        assert set(nodes) == {"robot_state_publisher", "joint_state_publisher"}
        rsp, jsp = nodes["robot_state_publisher"], nodes["joint_state_publisher"]
        assert rsp.parameters["robot_description"] == urdf_text
        u = _urdf(d / "roaz2.urdf")
        movable = {j.name for j in u.robot.joints if j.type != "fixed"}
        zeros = {k.removeprefix("zeros."): v for k, v in jsp.parameters.items() if k.startswith("zeros.")}
        assert set(zeros) == movable == {"ptu_pan_joint", "ptu_tilt_joint"}
        assert all(isinstance(v, float) for v in zeros.values())
        assert Path(jsp.arguments[0]).resolve() == (d / "roaz2.urdf").resolve()
        # what robot_state_publisher publishes at those joint positions: the calibration
        u.update_cfg(zeros)
        worst = max(worst, float(np.abs(u.get_transform("thermal_optical", "base_link")
                                        - c.T_body_cam("thermal", *angles)).max()),
                    float(np.abs(u.get_transform("visible_optical", "base_link") - c.T_body_cam("visible")).max()))
    print(f"bring-up URDF at the launch's joint positions vs lasercal pose: max deviation {worst:.1e}")
    assert worst < TOL
    nodes = run_launch_file(d / "bringup.launch.py", {"use_ptu_driver": "true"})
    assert [n.executable for n in nodes] == ["robot_state_publisher"]
    with pytest.raises(PortError):
        run_launch_file(d / "bringup.launch.py", {"ptu_pan_rad": "left"})


def test_bringup_and_tf2_frames_are_the_same(cal, tmp_path, capsys):  # noqa: F811
    d, c = _bringup(cal, tmp_path, capsys)
    path, _ = cal
    out, _ = run_ok([path, "--format", "tf2"], capsys)
    frames = {f for line in out.splitlines() if line.startswith("ros2 run")
              for f in (lambda a: (a["frame_id"], a["child_frame_id"]))(static_transform_publisher_args(
                  shlex.split(line)[4:-1]))}
    links = {link.name for link in _urdf(d / "roaz2.urdf").robot.links}
    assert frames <= links and "ptu_pan_base" not in frames | links


def test_ros2_needs_a_folder(cal, capsys, tmp_path):  # noqa: F811
    path, _ = cal
    run_error([path, "--format", "ros2"], capsys, "writes a folder", "--out DIR")
    run_error([path, "--format", "ros2", "--out", tmp_path / "x.launch.py"], capsys, "writes a folder")


# --- check_urdf -----------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def check_urdf():
    try:
        path, seconds = debpkg.ensure("check_urdf")
    except debpkg.PackageUnavailable as exc:
        pytest.skip(f"check_urdf (Debian liburdfdom-tools) unavailable: {exc}")
    if seconds:
        print(f"installed liburdfdom-tools in {seconds:.0f} s")
    return path


@pytest.mark.parametrize("flags", [[], ["--no-camera-links"]])
def test_check_urdf_accepts_the_urdf(cal, tmp_path, capsys, check_urdf, flags):  # noqa: F811
    path, _ = cal
    d, _ = _bringup(cal, tmp_path, capsys, *flags)
    run_ok([path, "--format", "urdf", "--out", tmp_path / "plain.urdf", *flags], capsys)
    for urdf in (d / "roaz2.urdf", tmp_path / "plain.urdf"):
        r = subprocess.run([check_urdf, str(urdf)], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stdout + r.stderr
        assert "Successfully Parsed XML" in r.stdout and "root Link: base_link" in r.stdout, r.stdout
        named = set(re.findall(r"child\(\d+\):\s+(\S+)", r.stdout))
        links = {link.name for link in _urdf(urdf).robot.links} - {"base_link"}
        assert named == links, (named, links)
