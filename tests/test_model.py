"""Tests of lasercal.model: strict readers (every error names file and key), round trips, atomic writers."""

from __future__ import annotations

import copy
import datetime as dt
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from lasercal.errors import InputError, LasercalError, ValidationError
from lasercal.geometry.pantilt import PanTiltChain
from lasercal.geometry.pose import T_from_rt, T_from_xyz_rpy
from lasercal.model import (Calibration, CameraResult, CaptureResult, load_calibration, load_camera_info,
                            load_robot, load_session, parse_target_spec, read_yaml, write_bytes_atomic,
                            write_calibration, write_camera_info, write_json_atomic, write_session,
                            write_yaml_atomic)
from lasercal.model import yamlio

OPTICAL = [-math.pi / 2, 0.0, -math.pi / 2]

ROBOT = {
    "schema_version": 1,
    "name": "testbot",
    "body_frame": "base_link",
    "fiducials": {
        "target": {"kind": "sphere", "diameter_m": 0.145},
        "points": [{"id": "F1", "xyz_m": [1.0, 0.5, 0.3]}, {"id": "F2", "xyz_m": [-1.0, 0.5, 0.4]},
                   {"id": "F3", "xyz_m": [0.2, 0.1, 2.0]}, {"id": "F4", "xyz_m": [0.5, -0.6, 1.0]}],
    },
    "cameras": {
        "visible": {"modality": "visible", "frame": "visible_optical", "intrinsics": "visible.yaml",
                    "mount": "body", "nominal": {"xyz_m": [1.6, 0.3, 1.2], "rpy_rad": OPTICAL}},
        "thermal": {"modality": "thermal", "frame": "thermal_optical", "intrinsics": "thermal.yaml", "mount": "ptu"},
    },
    "pan_tilts": {"ptu": {"encoders": True, "nominal": {
        "T_body_pan": {"xyz_m": [1.3, 0.0, 1.5], "rpy_rad": [0.0, 0.0, 0.0]},
        "T_pan_tilt": {"xyz_m": [0.0, 0.0, 0.12], "quat_xyzw": [0.0, 0.0, 0.0, 1.0]},
        "T_tilt_cam": {"xyz_m": [0.06, 0.0, 0.04], "rpy_rad": OPTICAL}}}},
}


def camera_info(w, h, f):
    return {"image_width": w, "image_height": h, "camera_name": "cam",
            "camera_matrix": {"rows": 3, "cols": 3, "data": [f, 0, w / 2, 0, f, h / 2, 0, 0, 1]},
            "distortion_model": "plumb_bob",
            "distortion_coefficients": {"rows": 1, "cols": 5, "data": [-0.1, 0.05, 0.001, -0.001, 0.0]}}


def write(path: Path, data) -> Path:
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


@pytest.fixture
def robot_dir(tmp_path):
    write(tmp_path / "visible.yaml", camera_info(1280, 1024, 1400.0))
    write(tmp_path / "thermal.yaml", camera_info(320, 240, 750.0))
    return tmp_path


def robot_file(robot_dir, edit=None) -> Path:
    data = copy.deepcopy(ROBOT)
    if edit:
        edit(data)
    return write(robot_dir / "robot.yaml", data)


def session_dict():
    return {"schema_version": 1, "robot": "robot.yaml",
            "scan": {"file": "scan.e57", "targets": {"kind": "sphere", "diameter_m": 0.145}},
            "captures": [{"id": "c001", "stamp": "2026-12-12T10:00:00.000Z",
                          "pan_tilt": {"ptu": {"pan_rad": 0.1, "tilt_rad": -0.05}},
                          "images": {"thermal": "images/thermal/c001.png", "visible": "images/visible/c001.png"}},
                         {"id": "c002", "images": {"visible": "images/visible/c002.png"}}]}


def session_file(robot_dir, edit=None) -> Path:
    robot_file(robot_dir)
    (robot_dir / "scan.e57").write_bytes(b"ASTM-E57")
    data = session_dict()
    if edit:
        edit(data)
    return write(robot_dir / "session.yaml", data)


def expect(fn, path, key, *fragments, cls=LasercalError) -> str:
    """Call fn, check it raises ``cls`` whose message names the file, the key and all fragments."""
    with pytest.raises(cls) as info:
        fn()
    msg = str(info.value)
    assert str(Path(path).resolve()) in msg or str(path) in msg, msg
    if key is not None:
        assert key in msg, msg
    for fragment in fragments:
        assert fragment in msg, msg
    return msg


# --- yamlio ----------------------------------------------------------------------------------------------------------

def test_read_yaml_errors(tmp_path):
    expect(lambda: read_yaml(tmp_path / "nope.yaml"), tmp_path / "nope.yaml", None, "not found", cls=InputError)
    bad = tmp_path / "bad.yaml"
    bad.write_text("a: 1\nb: [1, 2\nc: 3\n")
    expect(lambda: read_yaml(bad), bad, None, "YAML syntax error", "line ", cls=InputError)
    dup = tmp_path / "dup.yaml"
    dup.write_text("a: 1\nb: 2\na: 3\n")
    expect(lambda: read_yaml(dup), dup, None, "duplicate key 'a'", "line 3", cls=InputError)
    lst = tmp_path / "list.yaml"
    lst.write_text("- 1\n- 2\n")
    expect(lambda: read_yaml(lst), lst, None, "expected a mapping", cls=ValidationError)
    expect(lambda: read_yaml(tmp_path), tmp_path, None, "folder", cls=InputError)


def test_fields_types(tmp_path):
    f = yamlio.Fields({"n": True, "x": 1, "v": [1, 2], "q": [0, 0, 0, 0], "s": 3, "nan": float("nan")},
                      tmp_path / "f.yaml", "a.b")
    expect(lambda: f.req("n", float), tmp_path / "f.yaml", "a.b.n", "number", "bool")
    assert f.req("x", float) == 1.0 and isinstance(f.req("x", float), float)
    expect(lambda: f.req("v", yamlio.XYZ), tmp_path / "f.yaml", "a.b.v", "3 numbers")
    expect(lambda: f.req("q", yamlio.QUAT), tmp_path / "f.yaml", "a.b.q", "zero norm")
    expect(lambda: f.req("s", str), tmp_path / "f.yaml", "a.b.s", "string")
    expect(lambda: f.req("nan", float), tmp_path / "f.yaml", "a.b.nan", "finite")
    expect(lambda: f.req("missing", float), tmp_path / "f.yaml", "a.b.missing", "missing required key")
    g = yamlio.Fields({"mount": "body", "mout": 1}, tmp_path / "f.yaml", "cameras.thermal")
    g.req("mount")
    expect(g.done, tmp_path / "f.yaml", "cameras.thermal.mout", "did you mean 'mount'", "known keys: mount")


def test_write_yaml_round_trip_and_header(tmp_path):
    data = {"z": 1, "a": [0.1 + 0.2, 1e-17, 123456789.123456789], "m": {"k": np.float64(2.5), "arr": np.arange(3)}}
    path = write_yaml_atomic(tmp_path / "out" / "d.yaml", data, header_lines=["made by test", "command: x"])
    text = path.read_text()
    assert text.startswith("# made by test\n# command: x\n")
    back = read_yaml(path)
    assert list(back) == ["z", "a", "m"]
    assert back["a"] == data["a"] and back["m"] == {"k": 2.5, "arr": [0, 1, 2]}
    assert "a: [0.30000000000000004," in text
    assert oct(path.stat().st_mode & 0o777) != "0o600"


def test_atomic_writer_keeps_previous_file_on_failure(tmp_path, monkeypatch):
    path = write_yaml_atomic(tmp_path / "calibration.yaml", {"good": 1})

    def broken_dump(data, stream):
        stream.write("good: 2\npartial: [")
        stream.flush()
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(yamlio, "_dump_yaml", broken_dump)
    with pytest.raises(RuntimeError):
        write_yaml_atomic(path, {"good": 2})
    assert read_yaml(path) == {"good": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["calibration.yaml"]


def test_json_and_bytes_atomic(tmp_path):
    p = write_json_atomic(tmp_path / "a.json", {"b": np.float64(1.5), "a": [1, 2]})
    assert p.read_text().index('"b"') < p.read_text().index('"a"')
    expect(lambda: write_json_atomic(tmp_path / "n.json", {"x": {"y": [1.0, float("nan")]}}), tmp_path / "n.json",
           "x.y[1]", "non-finite", cls=ValidationError)
    assert not (tmp_path / "n.json").exists()
    assert write_bytes_atomic(tmp_path / "b.bin", b"\x00\x01").read_bytes() == b"\x00\x01"
    assert sorted(q.name for q in tmp_path.iterdir()) == ["a.json", "b.bin"]


# --- targets ---------------------------------------------------------------------------------------------------------

def test_target_specs(tmp_path):
    y = tmp_path / "s.yaml"
    assert parse_target_spec({"kind": "sphere", "diameter_m": 0.145}, y, "scan.targets").radius_m == 0.0725
    assert parse_target_spec({"kind": "checkerboard", "size_m": 0.2}, y, "scan.targets").size_m == 0.2
    (tmp_path / "picks.txt").write_text("1.0,2.0,3.0\n")
    assert parse_target_spec({"kind": "picked", "file": "picks.txt"}, y, "t").file == (tmp_path / "picks.txt").resolve()
    expect(lambda: parse_target_spec({"kind": "sphere", "diameter_m": 145}, y, "scan.targets"), y,
           "scan.targets.diameter_m", "millimetres?", cls=ValidationError)
    expect(lambda: parse_target_spec({"kind": "circle", "diameter_m": 0.001}, y, "scan.targets"), y,
           "scan.targets.diameter_m", "wrong units", cls=ValidationError)
    expect(lambda: parse_target_spec({"kind": "sphere", "diameter_m": -0.1}, y, "t"), y, "t.diameter_m", "positive")
    expect(lambda: parse_target_spec({"kind": "sphere", "size_m": 0.1, "diameter_m": 0.1}, y, "t"), y, "t.size_m",
           "unknown key")
    expect(lambda: parse_target_spec({"kind": "cube"}, y, "t"), y, "t.kind", "sphere, checkerboard")
    expect(lambda: parse_target_spec({"kind": "picked", "file": "x.txt"}, y, "t"), y, "t.file", "not found")


# --- intrinsics -------------------------------------------------------------------------------------------------------

def test_camera_info_round_trip_and_errors(tmp_path):
    p = write(tmp_path / "c.yaml", camera_info(320, 240, 750.0))
    cam = load_camera_info(p)
    assert cam.width == 320 and cam.fx == 750.0 and cam.dist.size == 5
    out = write_camera_info(tmp_path / "o.yaml", cam)
    again = load_camera_info(out)
    np.testing.assert_array_equal(again.K, cam.K)
    np.testing.assert_array_equal(again.dist, cam.dist)
    minimal = camera_info(64, 48, 50.0)
    del minimal["distortion_model"], minimal["distortion_coefficients"]
    assert load_camera_info(write(tmp_path / "m.yaml", minimal)).distortion_model == "plumb_bob"

    def bad(edit, key, *fragments):
        info = camera_info(320, 240, 750.0)
        edit(info)
        path = write(tmp_path / "bad.yaml", info)
        expect(lambda: load_camera_info(path), path, key, *fragments, cls=ValidationError)

    bad(lambda i: i.pop("image_width"), "image_width", "missing")
    bad(lambda i: i["camera_matrix"].update(data=[1, 2, 3]), "camera_matrix.data", "3 values")
    bad(lambda i: i["camera_matrix"]["data"].__setitem__(0, -5.0), "camera_matrix", "positive")
    bad(lambda i: i["distortion_coefficients"].update(cols=4, data=[0, 0, 0, 0]), "distortion_coefficients", "takes 5")
    bad(lambda i: i.update(distortion_model="fisheye"), "distortion_model", "equidistant")
    bad(lambda i: i.update(image_height=True), "image_height", "integer")
    bad(lambda i: i.update(camera_matrx=1), "camera_matrx", "did you mean 'camera_matrix'")


# --- robot -----------------------------------------------------------------------------------------------------------

def test_robot_loads(robot_dir):
    robot = load_robot(robot_file(robot_dir))
    assert robot.name == "testbot" and list(robot.cameras) == ["visible", "thermal"]
    assert [f.id for f in robot.fiducials] == ["F1", "F2", "F3", "F4"]
    vis = robot.cameras["visible"]
    np.testing.assert_allclose(vis.nominal_T_body_cam, T_from_xyz_rpy([1.6, 0.3, 1.2], OPTICAL), atol=1e-15)
    assert robot.cameras["thermal"].nominal_T_body_cam is None
    assert robot.cameras["thermal"].intrinsics.width == 320
    chain = robot.pan_tilts["ptu"].nominal
    np.testing.assert_allclose(robot.nominal_T_body_cam("thermal", 0.3, -0.1), chain.T_body_cam(0.3, -0.1))
    np.testing.assert_allclose(robot.nominal_T_body_cam("visible"), vis.nominal_T_body_cam)
    assert robot.pan_tilts["ptu"].encoders is True and robot.repeatability_tolerance is None
    with pytest.raises(InputError, match="no camera 'thermo'"):
        robot.nominal_T_body_cam("thermo")


def test_repository_robots_load():
    root = Path(__file__).resolve().parents[1] / "robots"
    for name in ("roaz2", "tigre"):
        if (root / f"{name}.yaml").exists():
            robot = load_robot(root / f"{name}.yaml")
            assert robot.repeatability_tolerance["yaw_rad"] > 0


ROBOT_ERRORS = [
    # (edit, key, fragments)
    (lambda d: d.update(schema_version=2), "schema_version", ["not supported"]),
    (lambda d: d["cameras"]["thermal"].update(mout="ptu"), "cameras.thermal.mout", ["did you mean 'mount'"]),
    (lambda d: d.update(fiducial={}), "fiducial", ["unknown key", "did you mean 'fiducials'"]),
    (lambda d: d["fiducials"]["points"][0].update(xyz_m=[1, True, 0]), "fiducials.points[0].xyz_m[1]", ["bool"]),
    (lambda d: d["fiducials"]["points"][0].update(xyz_m=[1, 2]), "fiducials.points[0].xyz_m", ["3 numbers"]),
    (lambda d: d["fiducials"].update(points=d["fiducials"]["points"][:2]), "fiducials.points", ["at least 3"]),
    (lambda d: d["fiducials"].update(points=[{"id": f"F{i}", "xyz_m": [0.5 * i, 0.2 * i, 1.0 + 0.0001 * i ** 2]}
                                             for i in range(4)]),
     "fiducials.points", ["collinear", "add a fiducial off the line through F0, F1"]),
    (lambda d: d["fiducials"]["points"][1].update(id="F1"), "fiducials.points[1].id", ["duplicate"]),
    (lambda d: d["fiducials"]["target"].update(diameter_m=145), "fiducials.target.diameter_m", ["millimetres?"]),
    (lambda d: d["cameras"]["thermal"].update(mount="ptu2"), "cameras.thermal.mount",
     ["camera 'thermal' is mounted on pan-tilt 'ptu2' which does not exist; pan_tilts has: ptu"]),
    (lambda d: d["cameras"]["thermal"].update(modality="infrared"), "cameras.thermal.modality", ["visible, thermal"]),
    (lambda d: d["cameras"]["thermal"].update(intrinsics="nope.yaml"), "cameras.thermal.intrinsics", ["not found"]),
    (lambda d: d["cameras"]["visible"].pop("nominal"), "cameras.visible.nominal", ["needs a nominal"]),
    (lambda d: d["cameras"]["thermal"].update(nominal={"xyz_m": [0, 0, 0], "rpy_rad": [0, 0, 0]}),
     "cameras.thermal.nominal", ["T_tilt_cam"]),
    (lambda d: d["cameras"]["visible"]["nominal"].update(quat_xyzw=[0, 0, 0, 1]), "cameras.visible.nominal",
     ["both"]),
    (lambda d: d["cameras"]["visible"]["nominal"].pop("rpy_rad"), "cameras.visible.nominal", ["no rotation"]),
    (lambda d: d["cameras"]["visible"]["nominal"].update(rpy_rad=[0, 0, float("inf")]),
     "cameras.visible.nominal.rpy_rad[2]", ["finite"]),
    (lambda d: d["pan_tilts"]["ptu"]["nominal"]["T_pan_tilt"].update(quat_xyzw=[0, 0, 0, 0]),
     "pan_tilts.ptu.nominal.T_pan_tilt.quat_xyzw", ["zero norm"]),
    (lambda d: d["pan_tilts"]["ptu"].update(encoders="yes please"), "pan_tilts.ptu.encoders", ["true or false"]),
    (lambda d: d["cameras"]["thermal"].update(frame="visible_optical"), "cameras.thermal.frame", ["also used"]),
    (lambda d: d["pan_tilts"].update(ptu2=copy.deepcopy(d["pan_tilts"]["ptu"])), "pan_tilts.ptu2", ["no camera"]),
    (lambda d: d.update(repeatability_tolerance={"x_m": 0.01}), "repeatability_tolerance.y_m", ["missing"]),
]


@pytest.mark.parametrize("edit,key,fragments", ROBOT_ERRORS)
def test_robot_errors(robot_dir, edit, key, fragments):
    path = robot_file(robot_dir, edit)
    expect(lambda: load_robot(path), path, key, *fragments, cls=ValidationError)


def test_robot_intrinsics_error_names_camera_info_file(robot_dir):
    bad = camera_info(320, 240, 750.0)
    bad["camera_matrix"]["data"] = [1, 2]
    write(robot_dir / "thermal.yaml", bad)
    expect(lambda: load_robot(robot_file(robot_dir)), robot_dir / "thermal.yaml", "camera_matrix.data")


def test_robot_missing_file(tmp_path):
    expect(lambda: load_robot(tmp_path / "robot.yaml"), tmp_path / "robot.yaml", None, "not found", cls=InputError)


# --- session ---------------------------------------------------------------------------------------------------------

def test_session_loads(robot_dir):
    path = session_file(robot_dir)
    s = load_session(robot_dir)
    assert s.path == path.resolve() and s.root == robot_dir.resolve() and s.robot.name == "testbot"
    assert s.scan_file == (robot_dir / "scan.e57").resolve() and s.scan_targets.diameter_m == 0.145
    c1, c2 = s.captures
    assert c1.stamp == "2026-12-12T10:00:00Z" and c2.stamp is None
    assert c1.pan_tilt == {"ptu": (0.1, -0.05)} and c2.pan_tilt == {}
    assert c1.images["thermal"] == (robot_dir / "images/thermal/c001.png").resolve()
    assert len(s.missing_images()) == 3
    (robot_dir / "images/visible").mkdir(parents=True)
    (robot_dir / "images/visible/c002.png").write_bytes(b"png")
    assert ("c002", "visible", c2.images["visible"]) not in s.missing_images()


def test_session_target_list(robot_dir):
    """scan.targets may list several kinds (a site with spheres, quadrant targets and heated disks)."""
    def kinds(d):
        d["scan"]["targets"] = [{"kind": "sphere", "diameter_m": 0.145}, {"kind": "checkerboard", "size_m": 0.2},
                                {"kind": "circle", "diameter_m": 0.1}]

    s = load_session(session_file(robot_dir, kinds))
    assert [t.kind for t in s.scan_target_specs] == ["sphere", "checkerboard", "circle"]
    assert s.scan_targets.kind == "sphere" and s.scan_target_specs[2].diameter_m == 0.1
    assert [t.kind for t in load_session(session_file(robot_dir)).scan_target_specs] == ["sphere"]


def test_session_stamps(robot_dir):
    def stamps(d):
        d["captures"][0]["stamp"] = dt.datetime(2026, 12, 12, 11, 0, 0, 250000,
                                                tzinfo=dt.timezone(dt.timedelta(hours=1)))
        d["captures"][1]["stamp"] = "2026-12-12T10:00:01+00:00"

    s = load_session(session_file(robot_dir, stamps))
    assert [c.stamp for c in s.captures] == ["2026-12-12T10:00:00.250Z", "2026-12-12T10:00:01Z"]
    # an unquoted YAML timestamp is parsed into a datetime by PyYAML
    path = robot_dir / "session.yaml"
    path.write_text(path.read_text().replace("'2026-12-12T10:00:01+00:00'", "2026-12-12T10:00:01.000Z"))
    assert load_session(path).captures[1].stamp == "2026-12-12T10:00:01Z"


SESSION_ERRORS = [
    (lambda d: d.update(schema_version=0), "schema_version", ["not supported"]),
    (lambda d: d.update(robot="other.yaml"), "robot", ["not found"]),
    (lambda d: d["scan"].update(file="scan.foo"), "scan.file", ["unknown scan format", ".e57"]),
    (lambda d: d["scan"].update(file="missing.e57"), "scan.file", ["not found"]),
    (lambda d: d["scan"]["targets"].update(diameter_m=145.0), "scan.targets.diameter_m", ["millimetres?"]),
    (lambda d: d["scan"].update(targets=[{"kind": "sphere", "diameter_m": 0.145},
                                         {"kind": "sphere", "diameter_m": 0.2}]), "scan.targets", ["kind twice"]),
    (lambda d: d["scan"].update(targets=[{"kind": "sphere", "diameter_m": 0.145},
                                         {"kind": "circle", "diameter_m": 100}]), "scan.targets[1].diameter_m",
     ["millimetres?"]),
    (lambda d: d["scan"].update(targets="sphere"), "scan.targets", ["target spec or a list"]),
    (lambda d: d.update(captures=[]), "captures", ["no captures"]),
    (lambda d: d["captures"][1].update(id="c001"), "captures[1].id", ["duplicate capture id 'c001'"]),
    (lambda d: d["captures"][1]["images"].update(thermo="x.png"), "captures[1].images.thermo",
     ["not a camera", "did you mean 'thermal'"]),
    (lambda d: d["captures"][0].pop("pan_tilt"), "captures[0].pan_tilt", ["on pan-tilt 'ptu'", "no angles"]),
    (lambda d: d["captures"][0]["pan_tilt"].update(ptu2={"pan_rad": 0, "tilt_rad": 0}), "captures[0].pan_tilt.ptu2",
     ["does not exist"]),
    (lambda d: d["captures"][0]["pan_tilt"]["ptu"].pop("tilt_rad"), "captures[0].pan_tilt.ptu.tilt_rad", ["missing"]),
    (lambda d: d["captures"][0]["pan_tilt"]["ptu"].update(pan_rad=False), "captures[0].pan_tilt.ptu.pan_rad",
     ["bool"]),
    (lambda d: d["captures"][0].update(stamp="yesterday"), "captures[0].stamp", ["ISO 8601"]),
    (lambda d: d["captures"][0].update(stamp="2026-12-12"), "captures[0].stamp", ["ISO 8601"]),
    (lambda d: d["captures"][0].update(imagse={}), "captures[0].imagse", ["did you mean 'images'"]),
]


@pytest.mark.parametrize("edit,key,fragments", SESSION_ERRORS)
def test_session_errors(robot_dir, edit, key, fragments):
    path = session_file(robot_dir, edit)
    expect(lambda: load_session(path), path, key, *fragments, cls=ValidationError)


def test_write_session_round_trip(robot_dir):
    robot_file(robot_dir)
    (robot_dir / "scan.e57").write_bytes(b"")
    d = session_dict()
    d["captures"][0]["stamp"] = dt.datetime(2026, 1, 2, 3, 4, 5, tzinfo=dt.timezone.utc)
    d["captures"][0]["images"]["visible"] = Path("images/visible/c001.png")
    path = write_session(robot_dir, d)
    assert path == robot_dir / "session.yaml"
    s = load_session(path)
    assert s.captures[0].stamp == "2026-01-02T03:04:05Z"
    assert s.captures[0].images["visible"] == (robot_dir / "images/visible/c001.png").resolve()


# --- calibration -----------------------------------------------------------------------------------------------------

def make_calibration(seed=0) -> Calibration:
    rng = np.random.default_rng(seed)

    def T():
        return T_from_rt(np.concatenate([rng.normal(0, 1.0, 3), rng.normal(0, 2.0, 3)]))

    sigma = dict(zip(("x_m", "y_m", "z_m", "roll_rad", "pitch_rad", "yaw_rad"), rng.uniform(1e-4, 1e-2, 6)))
    T_scan = T()
    T_scan[:3, 3] += [312345.678, 4567890.123, 45.6]  # UTM-sized numbers must survive
    A = rng.normal(scale=1e-3, size=(6, 6))
    return Calibration(
        robot="testbot", body_frame="base_link", generated={"time": "t", "lasercal_version": "0", "command": "c"},
        T_body_scan=T_scan, T_body_scan_rms_m=0.0021,
        cameras={"visible": CameraResult("visible_optical", "body", T(), sigma, 0.31, A @ A.T),
                 "thermal": CameraResult("thermal_optical", "ptu", None, None, 0.42)},
        pan_tilts={"ptu": PanTiltChain(T(), T(), T())},
        captures={"c001": {"visible": CaptureResult(T(), sigma, 0.3, 64), "thermal": CaptureResult(T(), None, 0.5, 9)},
                  "002": {"visible": CaptureResult(T(), sigma, None, 12)}},
        extra={"diagnostics": {"outliers": 0}}, robot_file="../robots/testbot.yaml")


def assert_calibrations_equal(a: Calibration, b: Calibration, atol=1e-12):
    def close(x, y):  # rotation to atol; translation exactly (floats are written by repr)
        np.testing.assert_allclose(x[:3, :3], y[:3, :3], rtol=0, atol=atol)
        np.testing.assert_array_equal(x[:3, 3], y[:3, 3])
        np.testing.assert_array_equal(y[3], [0, 0, 0, 1])

    close(a.T_body_scan, b.T_body_scan)
    assert a.T_body_scan_rms_m == b.T_body_scan_rms_m
    assert (a.robot, a.body_frame, a.extra, a.robot_file) == (b.robot, b.body_frame, b.extra, b.robot_file)
    assert list(a.cameras) == list(b.cameras)
    for name, ca in a.cameras.items():
        cb = b.cameras[name]
        assert (ca.frame, ca.mount, ca.sigma, ca.rms_px) == (cb.frame, cb.mount, cb.sigma, cb.rms_px)
        assert (ca.T_body_cam is None) == (cb.T_body_cam is None)
        assert (ca.cov is None) == (cb.cov is None)
        if ca.cov is not None:
            np.testing.assert_array_equal(ca.cov, cb.cov)
        if ca.T_body_cam is not None:
            close(ca.T_body_cam, cb.T_body_cam)
    for name, pa in a.pan_tilts.items():
        for k in ("T_body_pan", "T_pan_tilt", "T_tilt_cam"):
            close(getattr(pa, k), getattr(b.pan_tilts[name], k))
    assert list(a.captures) == list(b.captures)
    for cid, per in a.captures.items():
        assert list(per) == list(b.captures[cid])
        for cam, ra in per.items():
            rb = b.captures[cid][cam]
            close(ra.T_body_cam, rb.T_body_cam)
            assert (ra.sigma, ra.rms_px, ra.n_points) == (rb.sigma, rb.rms_px, rb.n_points)


def test_calibration_round_trip(tmp_path):
    for seed in range(5):
        cal = make_calibration(seed)
        path = write_calibration(tmp_path / "out" / "calibration.yaml", cal, command=["lasercal", "calibrate", "s x"])
        back = load_calibration(path)
        assert_calibrations_equal(cal, back)
        assert back.generated["command"] == "lasercal calibrate 's x'"
        assert back.generated["time"].endswith("Z") and back.generated["lasercal_version"]
        np.testing.assert_allclose(back.T_body_cam("thermal", 0.2, -0.1),
                                   cal.pan_tilts["ptu"].T_body_cam(0.2, -0.1), atol=1e-12)
    text = path.read_text()
    assert text.startswith("# lasercal calibration")
    assert "# command: lasercal calibrate 's x'" in text
    assert list(read_yaml(path)) == ["schema_version", "robot", "body_frame", "generated", "T_body_scan", "cameras",
                                     "pan_tilts", "captures", "robot_file", "covariance", "diagnostics"]
    assert list(read_yaml(path)["covariance"]) == ["order", "visible"]
    assert list(read_yaml(path)["T_body_scan"]) == ["xyz_m", "quat_xyzw", "rms_m"]
    assert "thermal:\n    frame: thermal_optical\n    mount: ptu\n    rms_px: 0.42\n" in text


@pytest.mark.parametrize("where", ["rms", "sigma", "pose", "capture"])
def test_calibration_refuses_nan(tmp_path, where):
    cal = make_calibration()
    if where == "rms":
        cal.cameras["visible"] = CameraResult("visible_optical", "body", np.eye(4), None, float("nan"))
        key = "cameras.visible.rms_px"
    elif where == "sigma":
        cal.cameras["visible"].sigma["yaw_rad"] = float("inf")
        key = "cameras.visible.sigma.yaw_rad"
    elif where == "pose":
        cal.T_body_scan[0, 3] = float("nan")
        key = "T_body_scan.xyz_m[0]"
    else:
        cal.captures["c001"]["thermal"] = CaptureResult(np.full((4, 4), np.nan), None, 0.5, 9)
        key = "captures.c001.thermal.T_body_cam.xyz_m[0]"
    path = tmp_path / "calibration.yaml"
    path.write_text("previous: result\n")
    expect(lambda: write_calibration(path, cal, command="x"), path, key, "non-finite", cls=ValidationError)
    assert path.read_text() == "previous: result\n"
    assert [p.name for p in tmp_path.iterdir()] == ["calibration.yaml"]


CALIBRATION_ERRORS = [
    (lambda d: d.update(schema_version="1"), "schema_version", ["integer"]),
    (lambda d: d["cameras"]["visible"].update(rms_pix=1.0), "cameras.visible.rms_pix", ["did you mean 'rms_px'"]),
    (lambda d: d["cameras"]["visible"]["T_body_cam"].pop("quat_xyzw"), "cameras.visible.T_body_cam",
     ["no rotation"]),
    (lambda d: d["cameras"]["visible"]["T_body_cam"].update(rpy_rad=[0, 0, 0]),
     "cameras.visible.T_body_cam.rpy_rad", ["unknown key"]),
    (lambda d: d["cameras"]["visible"]["sigma"].update(x_m=-1.0), "cameras.visible.sigma.x_m", ["negative"]),
    (lambda d: d["cameras"]["visible"]["sigma"].update(x_m=".nan"), "cameras.visible.sigma.x_m", ["number"]),
    (lambda d: d["cameras"]["thermal"].update(mount="ptu9"), "cameras.thermal.mount", ["not in pan_tilts"]),
    (lambda d: d["captures"]["c001"].update(lidar={}), "captures.c001.lidar", ["not one of the cameras"]),
    (lambda d: d["captures"]["c001"]["visible"].update(n_points=True), "captures.c001.visible.n_points", ["integer"]),
    (lambda d: d["T_body_scan"].pop("rms_m"), "T_body_scan.rms_m", ["missing"]),
    (lambda d: d.update(robot_file=3), "robot_file", ["string"]),
    (lambda d: d["covariance"].update(order="rotX rotY rotZ x y z"), "covariance.order", ["this lasercal reads"]),
    (lambda d: d["covariance"].update(thermal=d["covariance"]["visible"]), "covariance.thermal",
     ["not a fixed camera"]),
    (lambda d: d["covariance"]["visible"].pop(), "covariance.visible", ["6x6"]),
    (lambda d: d["covariance"]["visible"][2].append(0.0), "covariance.visible", ["6x6"]),
    (lambda d: d["covariance"]["visible"][1].__setitem__(3, "x"), "covariance.visible[1][3]", ["number"]),
]


@pytest.mark.parametrize("edit,key,fragments", CALIBRATION_ERRORS)
def test_calibration_errors(tmp_path, edit, key, fragments):
    good = write_calibration(tmp_path / "good.yaml", make_calibration(), command="x")
    data = read_yaml(good)
    edit(data)
    path = write(tmp_path / "calibration.yaml", data)
    expect(lambda: load_calibration(path), path, key, *fragments, cls=ValidationError)


def test_calibration_nan_in_file_rejected(tmp_path):
    good = write_calibration(tmp_path / "good.yaml", make_calibration(), command="x")
    path = tmp_path / "calibration.yaml"
    path.write_text(good.read_text().replace("rms_px: 0.31", "rms_px: .nan"))
    expect(lambda: load_calibration(path), path, "cameras.visible.rms_px", "finite", cls=ValidationError)


def test_misspelt_required_key_is_named(robot_dir):
    path = robot_file(robot_dir, lambda d: d.update(fiducals=d.pop("fiducials")))
    expect(lambda: load_robot(path), path, "fiducials", "found 'fiducals'", cls=ValidationError)
