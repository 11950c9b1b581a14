"""Scan and picked-point readers (lasercal.scan.read, lasercal.scan.picks) and ``lasercal scan-info``.

Real files (read in place from ../shared/realdata through the ``realdata`` fixture of conftest.py; skipped when
absent) must load with their exact counts; synthetic files written in tmp_path with pye57, libE57 nodes, open3d,
laspy and plain text must round-trip in float64 (sub-micrometre at UTM scale); every bad input must raise InputError
naming the file.
"""

from __future__ import annotations

import json
import uuid
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lasercal.cli import main
from lasercal.errors import InputError
from lasercal.scan import looks_like_millimetres, read_picks, read_scan

PUMP_FILE = "pumpAVisualReferenceImage.e57"   # in the real-data folder e57_pump


@pytest.fixture(scope="module")
def pump(realdata):
    """The real pump scan (pye57's test file): one organised scan of 155 201 points."""
    return realdata("e57_pump") / PUMP_FILE


@pytest.fixture(scope="module")
def libe57(realdata):
    """The libE57Format test-data folder."""
    return realdata("e57_libe57format_testdata")

UTM = np.array([345678.125, 5234567.875, 312.25])  # a georeferenced origin: UTM easting/northing, height (m)


def random_pose(rng, origin=None, spread_m=20.0):
    """(quat_wxyz (4,), translation (3,), T (4, 4)) of a random non-identity pose near ``origin`` (default 0)."""
    origin = np.zeros(3) if origin is None else origin
    R = Rotation.from_rotvec(rng.normal(size=3) * 0.8)
    x, y, z, w = R.as_quat()
    t = origin + rng.uniform(-spread_m, spread_m, 3)
    T = np.eye(4)
    T[:3, :3] = R.as_matrix()
    T[:3, 3] = t
    return np.array([w, x, y, z]), t, T


def room_points(rng, n, size_m=(10.0, 8.0, 3.0)):
    """(n, 3) points on the walls, floor and ceiling of a box, as a scanner in its middle would see them."""
    size = np.asarray(size_m)
    p = rng.uniform(-0.5, 0.5, (n, 3)) * size
    face = rng.integers(0, 6, n)
    axis, side = face // 2, np.where(face % 2 == 0, -0.5, 0.5)
    p[np.arange(n), axis] = side * size[axis]
    return p


# --- real files ----------------------------------------------------------------------------------------------------

def test_pump_scan_exact_counts_grid_and_fields(pump):
    scan = read_scan(pump)
    assert scan.n_points == 155_201
    assert len(scan.parts) == 1
    part = scan.parts[0]
    assert part.name == "pumpA"
    # E57 indexBounds: rowIndex 0..1073, columnIndex 0..344 -> (rows, cols) = (1074, 345); a column is a vertical
    # profile (one azimuth), so the grid is 345 profiles of 1074 elevations each.
    assert part.grid == (1074, 345)
    row, col = scan.organised(0)
    assert row.dtype == np.int32 and col.dtype == np.int32
    assert (row.min(), row.max(), col.min(), col.max()) == (0, 1073, 0, 344)
    assert len(set(zip(row.tolist(), col.tolist()))) == 155_201  # one point per grid cell
    assert part.fields == ["cartesianX", "cartesianY", "cartesianZ", "intensity", "colorRed", "colorGreen",
                           "colorBlue", "rowIndex", "columnIndex", "cartesianInvalidState"]
    assert scan.points.dtype == np.float64 and scan.points.shape == (155_201, 3)
    assert scan.points.flags["C_CONTIGUOUS"]
    np.testing.assert_array_equal(part.T_file_scan, np.eye(4))
    # The file's own cartesianBounds.
    np.testing.assert_allclose(scan.points.min(axis=0), [-2.903764, -5.301103, -1.899705], atol=2e-6)
    np.testing.assert_allclose(scan.points.max(axis=0), [1.721604, -0.792647, 1.843003], atol=2e-6)
    assert scan.intensity.dtype == np.float32 and 0.0 <= scan.intensity.min() < scan.intensity.max() <= 1.0
    assert scan.color.dtype == np.uint8 and scan.color.shape == (155_201, 3)
    image = part.to_grid(scan.intensity)
    assert image.shape == (1074, 345) and np.isfinite(image).sum() == 155_201


def test_pump_scan_matches_pye57_own_reader(pump):
    import pye57

    ref = pye57.E57(str(pump)).read_scan(0, intensity=True, colors=True, row_column=True)
    scan = read_scan(pump)
    np.testing.assert_array_equal(scan.points[:, 0], ref["cartesianX"])
    np.testing.assert_array_equal(scan.points[:, 2], ref["cartesianZ"])
    np.testing.assert_array_equal(scan.color[:, 1], ref["colorGreen"])
    np.testing.assert_array_equal(scan.parts[0].row, ref["rowIndex"])
    np.testing.assert_allclose(scan.intensity, ref["intensity"], atol=1e-6)  # intensityLimits are [0, 1]


@pytest.mark.parametrize("relpath, name, n_points, color_max", [
    ("reference/bunnyDouble.e57", "bunny", 30_571, None),
    ("reference/bunnyInt32.e57", "bunny", 30_571, None),
    ("self/ColouredCubeFloat.e57", "scan0", 7_680, 255),
    # 16-bit colour (0..65535) written by las2e57: pye57's read_scan_raw fails on it (uint8 buffers).
    ("3rdParty/las2e57/ColourRepresentation.e57", "scan0", 153, 254),
])
def test_libe57format_files(libe57, relpath, name, n_points, color_max):
    scan = read_scan(libe57 / relpath)
    assert scan.n_points == n_points
    assert [p.name for p in scan.parts] == [name]
    assert scan.parts[0].grid is None
    np.testing.assert_array_equal(scan.parts[0].T_file_scan, np.eye(4))  # none of these files has a pose
    if color_max is None:
        assert scan.color is None
    else:
        assert scan.color.dtype == np.uint8 and int(scan.color.max()) == color_max


def test_bunny_double_and_scaled_integer_agree(libe57):
    a = read_scan(libe57 / "reference/bunnyDouble.e57").points
    b = read_scan(libe57 / "reference/bunnyInt32.e57").points
    np.testing.assert_allclose(a, b, atol=1e-6)  # bunnyInt32 stores 1e-6 m integers
    extent = np.ptp(a, axis=0)
    assert 0.1 < extent.max() < 0.3  # the Stanford bunny, in metres


def test_e57_with_only_images_is_an_input_error(libe57):
    path = libe57 / "self/PinholeImageWithDistortionParameters.e57"
    with pytest.raises(InputError, match="no 3D scan") as err:
        read_scan(path)
    assert str(path) in str(err.value)


def test_realdata_folder_follows_the_environment_variable(tmp_path, monkeypatch):
    from conftest import REALDATA_ENV, realdata_dir

    (tmp_path / "e57_pump").mkdir()
    monkeypatch.setenv(REALDATA_ENV, str(tmp_path))
    assert realdata_dir("e57_pump") == tmp_path / "e57_pump"
    with pytest.raises(pytest.skip.Exception, match="'thermal_board_czha626' not found"):
        realdata_dir("thermal_board_czha626")


# --- synthetic E57 -------------------------------------------------------------------------------------------------

def write_e57_nodes(path, scans):
    """Write an E57 file from libE57 nodes (double coordinates, any fields), for cases pye57's writer cannot make
    (spherical coordinates, every point invalid). ``scans``: list of dicts ``name, fields {name: array},
    quat_wxyz or None, translation or None``."""
    import pye57
    from pye57 import libe57

    e57 = pye57.E57(str(path), mode="w")
    imf = e57.image_file
    for s in scans:
        node = libe57.StructureNode(imf)
        node.set("guid", libe57.StringNode(imf, "{%s}" % uuid.uuid4()))
        node.set("name", libe57.StringNode(imf, s["name"]))
        if s.get("quat_wxyz") is not None:
            pose = libe57.StructureNode(imf)
            rot, tr = libe57.StructureNode(imf), libe57.StructureNode(imf)
            for k, v in zip("wxyz", s["quat_wxyz"]):
                rot.set(k, libe57.FloatNode(imf, float(v)))
            for k, v in zip("xyz", s["translation"]):
                tr.set(k, libe57.FloatNode(imf, float(v)))
            pose.set("rotation", rot)
            pose.set("translation", tr)
            node.set("pose", pose)
        proto = libe57.StructureNode(imf)
        arrays = {}
        for fname, values in s["fields"].items():
            values = np.asarray(values)
            if np.issubdtype(values.dtype, np.floating):
                arrays[fname] = np.ascontiguousarray(values, dtype=np.float64)
                proto.set(fname, libe57.FloatNode(imf, 0.0, libe57.E57_DOUBLE, -1e7, 1e7))
            else:
                arrays[fname] = np.ascontiguousarray(values, dtype=np.longlong)
                proto.set(fname, libe57.IntegerNode(imf, int(values.min()), int(values.min()), int(values.max())))
        points = libe57.CompressedVectorNode(imf, proto, libe57.VectorNode(imf, True))
        node.set("points", points)
        e57.data3d.append(node)
        n = len(next(iter(arrays.values())))
        buffers = libe57.VectorSourceDestBuffer()
        for fname, a in arrays.items():
            buffers.append(libe57.SourceDestBuffer(imf, fname, a, n, True, True))
        writer = points.writer(buffers)
        writer.write(n)
        writer.close()
    e57.close()


@pytest.mark.parametrize("origin", [np.zeros(3), UTM], ids=["local", "utm"])
def test_e57_multi_scan_poses_round_trip_float64(tmp_path, origin):
    import pye57

    rng = np.random.default_rng(7 if origin[0] == 0 else 8)
    path = tmp_path / "two_scans.e57"
    e57 = pye57.E57(str(path), mode="w")
    truth = []
    for k, n in enumerate((2000, 1500)):
        quat_wxyz, t, T = random_pose(rng, origin)
        # pye57's writer stores coordinates as float32 in the scanner frame: the truth is the float32 value.
        local = room_points(rng, n).astype(np.float32).astype(np.float64)
        data = {"cartesianX": local[:, 0], "cartesianY": local[:, 1], "cartesianZ": local[:, 2],
                "intensity": rng.uniform(0.1, 0.9, n).astype(np.float32)}
        valid = np.ones(n, bool)
        if k == 1:  # the second scan: organised, with invalid returns to drop
            rows = 30                # x 50 columns: the 1500 points
            data["rowIndex"] = (np.arange(n) % rows).astype(np.uint16)
            data["columnIndex"] = (np.arange(n) // rows).astype(np.uint16)
            state = np.zeros(n, np.int8)
            state[rng.choice(n, 100, replace=False)] = 2
            state[rng.choice(np.flatnonzero(state == 0), 20, replace=False)] = 1
            data["cartesianInvalidState"] = state
            valid = state == 0
        e57.write_scan_raw(data, name=f"setup{k}", rotation=quat_wxyz, translation=t)
        truth.append((quat_wxyz, T, local[valid] @ T[:3, :3].T + T[:3, 3], data, valid))
    e57.close()

    scan = read_scan(path)
    assert [p.name for p in scan.parts] == ["setup0", "setup1"]
    assert [p.n_points for p in scan.parts] == [2000, 1380]
    assert scan.n_points == 3380 and scan.points.dtype == np.float64
    for part, sl, (_, T, p_file, _, _) in zip(scan.parts, scan.part_slices(), truth):
        np.testing.assert_allclose(part.T_file_scan, T, atol=1e-12)
        assert np.abs(part.points - p_file).max() < 1e-6  # metres, also at 5 000 km northing
        assert np.shares_memory(part.points, scan.points)
        np.testing.assert_array_equal(scan.points[sl], part.points)
    second = scan.parts[1]
    assert second.grid == (30, 50)
    np.testing.assert_array_equal(second.row, truth[1][3]["rowIndex"][truth[1][4]])
    np.testing.assert_array_equal(second.col, truth[1][3]["columnIndex"][truth[1][4]])
    assert scan.parts[0].grid is None and scan.parts[0].row is None
    assert scan.intensity.shape == (3380,) and scan.intensity.dtype == np.float32


def test_scan_info_json_on_multi_scan_file(tmp_path, capsys):
    import pye57

    rng = np.random.default_rng(11)
    path = tmp_path / "georef.e57"
    e57 = pye57.E57(str(path), mode="w")
    poses = []
    for k in range(2):
        quat_wxyz, t, T = random_pose(rng, UTM)
        local = room_points(rng, 500).astype(np.float32)
        e57.write_scan_raw({"cartesianX": local[:, 0], "cartesianY": local[:, 1], "cartesianZ": local[:, 2]},
                           name=f"s{k}", rotation=quat_wxyz, translation=t)
        poses.append((quat_wxyz, t))
    e57.close()
    assert main(["scan-info", str(path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["points"] == 1000
    for entry, (quat_wxyz, t) in zip(out["scans"], poses):
        assert entry["grid"] is None and entry["points"] == 500
        np.testing.assert_allclose(entry["T_file_scan"]["xyz_m"], t, atol=1e-9)
        q_xyzw = np.r_[quat_wxyz[1:], quat_wxyz[0]] * np.sign(quat_wxyz[0])
        np.testing.assert_allclose(entry["T_file_scan"]["quat_xyzw"], q_xyzw, atol=1e-12)


def test_e57_spherical_only_is_converted(tmp_path):
    rng = np.random.default_rng(3)
    n = 800
    rae = np.column_stack([rng.uniform(1, 60, n), rng.uniform(-np.pi, np.pi, n), rng.uniform(-1.2, 1.2, n)])
    state = np.zeros(n, np.int8)
    state[:40] = 1
    quat_wxyz, t, T = random_pose(rng, UTM)
    path = tmp_path / "spherical.e57"
    write_e57_nodes(path, [{"name": "sph", "quat_wxyz": quat_wxyz, "translation": t,
                            "fields": {"sphericalRange": rae[:, 0], "sphericalAzimuth": rae[:, 1],
                                       "sphericalElevation": rae[:, 2], "sphericalInvalidState": state}}])
    scan = read_scan(path)
    r, az, el = rae[40:].T
    local = np.column_stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)])
    assert scan.n_points == n - 40
    assert np.abs(scan.points - (local @ T[:3, :3].T + T[:3, 3])).max() < 1e-6


def test_e57_pose_read_by_name_not_child_order(tmp_path):
    """A writer may store the quaternion children in any order (here z, y, x, w): read them by name."""
    import pye57
    from pye57 import libe57

    rng = np.random.default_rng(5)
    quat_wxyz, t, T = random_pose(rng)
    local = room_points(rng, 300)
    e57 = pye57.E57(str(tmp_path / "order2.e57"), mode="w")
    imf = e57.image_file
    node = libe57.StructureNode(imf)
    node.set("guid", libe57.StringNode(imf, "{%s}" % uuid.uuid4()))
    pose, rot, tr = (libe57.StructureNode(imf) for _ in range(3))
    for k in "zyxw":
        rot.set(k, libe57.FloatNode(imf, float(quat_wxyz["wxyz".index(k)])))
    for k in "zyx":
        tr.set(k, libe57.FloatNode(imf, float(t["xyz".index(k)])))
    pose.set("rotation", rot)
    pose.set("translation", tr)
    node.set("pose", pose)
    proto = libe57.StructureNode(imf)
    arrays = [np.ascontiguousarray(local[:, k]) for k in range(3)]
    for name in ("cartesianX", "cartesianY", "cartesianZ"):
        proto.set(name, libe57.FloatNode(imf, 0.0, libe57.E57_DOUBLE, -1e7, 1e7))
    points = libe57.CompressedVectorNode(imf, proto, libe57.VectorNode(imf, True))
    node.set("points", points)
    e57.data3d.append(node)
    buffers = libe57.VectorSourceDestBuffer()
    for name, a in zip(("cartesianX", "cartesianY", "cartesianZ"), arrays):
        buffers.append(libe57.SourceDestBuffer(imf, name, a, len(a), True, True))
    writer = points.writer(buffers)
    writer.write(len(local))
    writer.close()
    e57.close()
    scan = read_scan(tmp_path / "order2.e57")
    np.testing.assert_allclose(scan.parts[0].T_file_scan, T, atol=1e-12)
    assert np.abs(scan.points - (local @ T[:3, :3].T + T[:3, 3])).max() < 1e-9
    assert scan.parts[0].name == "scan0"  # no name in the file


def test_progress_is_reported(pump):
    calls = []
    read_scan(pump, progress=lambda done, total: calls.append((done, total)))
    assert calls and calls[-1] == (155_201, 155_201)


# --- PLY, PCD, LAS, ASCII ------------------------------------------------------------------------------------------

def _o3d_cloud(points, intensity=None):
    import open3d as o3d

    pc = o3d.t.geometry.PointCloud()
    pc.point.positions = o3d.core.Tensor(points)
    if intensity is not None:
        pc.point.intensity = o3d.core.Tensor(intensity.reshape(-1, 1))
    return pc


@pytest.mark.parametrize("ext", ["ply", "pcd"])
def test_open3d_formats_round_trip_float64_with_intensity(tmp_path, ext):
    import open3d as o3d

    rng = np.random.default_rng(1)
    points = UTM + room_points(rng, 3000)
    intensity = rng.uniform(0, 1, 3000).astype(np.float32)
    path = tmp_path / f"cloud.{ext}"
    assert o3d.t.io.write_point_cloud(str(path), _o3d_cloud(points, intensity), write_ascii=False)
    scan = read_scan(path)
    assert scan.points.dtype == np.float64
    np.testing.assert_array_equal(scan.points, points)  # binary float64: exact
    np.testing.assert_array_equal(scan.intensity, intensity)
    assert scan.parts[0].grid is None and "intensity" in scan.parts[0].fields


def test_organised_pcd_keeps_grid_and_drops_nan_returns(tmp_path):
    rows, cols = 3, 4
    rng = np.random.default_rng(2)
    pts = rng.uniform(-5, 5, (rows * cols, 3))
    pts[[1, 6, 11]] = np.nan  # no return
    lines = ["# .PCD v0.7", "VERSION 0.7", "FIELDS x y z intensity", "SIZE 8 8 8 4", "TYPE F F F F",
             "COUNT 1 1 1 1", f"WIDTH {cols}", f"HEIGHT {rows}", "VIEWPOINT 0 0 0 1 0 0 0",
             f"POINTS {rows * cols}", "DATA ascii"]
    lines += [f"{x:.12g} {y:.12g} {z:.12g} {k / 12:.6f}" for k, (x, y, z) in enumerate(pts)]
    path = tmp_path / "organised.pcd"
    path.write_text("\n".join(lines) + "\n")
    scan = read_scan(path)
    keep = np.setdiff1d(np.arange(rows * cols), [1, 6, 11])
    assert scan.n_points == 9 and scan.parts[0].grid == (rows, cols)
    np.testing.assert_allclose(scan.points, pts[keep], atol=1e-9)
    np.testing.assert_array_equal(scan.parts[0].row, keep // cols)
    np.testing.assert_array_equal(scan.parts[0].col, keep % cols)


def _write_las(path, points, intensity, scale=0.001):
    import laspy

    las = laspy.create(point_format=3, file_version="1.2")
    las.header.offsets = np.floor(points.min(axis=0))
    las.header.scales = np.array([scale] * 3)
    las.x, las.y, las.z = points[:, 0], points[:, 1], points[:, 2]
    las.intensity = intensity
    las.red = las.green = las.blue = np.full(len(points), 65535, np.uint16)
    las.write(str(path))


def test_las_round_trip_float64(tmp_path):
    rng = np.random.default_rng(4)
    # Points on the file's 1 mm grid, so the round trip is exact up to float64 rounding.
    points = np.round((UTM + room_points(rng, 2000)) * 1000) / 1000
    intensity = rng.integers(0, 65536, 2000).astype(np.uint16)
    path = tmp_path / "cloud.las"
    _write_las(path, points, intensity)
    scan = read_scan(path)
    assert np.abs(scan.points - points).max() < 1e-8
    np.testing.assert_allclose(scan.intensity, intensity / 65535.0, atol=1e-6)
    assert scan.color.dtype == np.uint8 and scan.color.max() == 255
    assert "intensity" in scan.parts[0].fields


def test_laz_without_backend_says_how_to_fix(tmp_path):
    import laspy

    if laspy.LazBackend.detect_available():
        pytest.skip("a LAZ backend is installed")
    rng = np.random.default_rng(4)
    path = tmp_path / "cloud.laz"
    _write_las(tmp_path / "cloud.las", UTM + room_points(rng, 100), np.zeros(100, np.uint16))
    raw = bytearray((tmp_path / "cloud.las").read_bytes())
    raw[104] |= 0x80  # point data format id with the LAZ compression bit: what a .laz file has
    path.write_bytes(bytes(raw))
    with pytest.raises(InputError, match="lazrs") as err:
        read_scan(path)
    assert str(path) in str(err.value)


@pytest.mark.parametrize("ext, sep, header", [
    ("xyz", " ", None), ("xyz", "\t", None), ("txt", " ", "x y z intensity"), ("txt", ";", None),
    ("csv", ",", "x,y,z,intensity"), ("csv", ";", "X;Y;Z;Intensity"), ("txt", ",", "//X,Y,Z,Intensity"),
])
def test_ascii_round_trip(tmp_path, ext, sep, header):
    rng = np.random.default_rng(6)
    points = UTM + room_points(rng, 500)
    intensity = rng.integers(0, 2048, 500)
    lines = [header] if header else []
    lines += [sep.join([f"{x:.9f}", f"{y:.9f}", f"{z:.9f}", str(i)]) for (x, y, z), i in zip(points, intensity)]
    path = tmp_path / f"cloud.{ext}"
    path.write_text("\n".join(lines) + "\n")
    scan = read_scan(path)
    assert np.abs(scan.points - points).max() < 1e-8
    np.testing.assert_allclose(scan.intensity, intensity / 4095.0, atol=1e-6)  # 12-bit counts


def test_ascii_three_columns(tmp_path):
    points = UTM + np.random.default_rng(9).uniform(-3, 3, (50, 3))
    path = tmp_path / "cloud.xyz"
    np.savetxt(path, points, fmt="%.12f")
    scan = read_scan(path)
    assert scan.intensity is None and np.abs(scan.points - points).max() < 1e-9


# --- millimetres ---------------------------------------------------------------------------------------------------

def test_millimetre_scan_is_refused_but_utm_metres_are_not(tmp_path):
    import open3d as o3d

    rng = np.random.default_rng(10)
    room_m = room_points(rng, 200_000, size_m=(30.0, 20.0, 4.0))
    assert not looks_like_millimetres(UTM + room_m)[0]           # huge coordinates, small extent: metres
    is_mm, extent, spacing = looks_like_millimetres(room_m * 1000)
    assert is_mm and extent > 2000 and spacing > 0.5
    path = tmp_path / "room_mm.ply"
    assert o3d.t.io.write_point_cloud(str(path), _o3d_cloud(room_m * 1000))
    with pytest.raises(InputError, match="millimetres") as err:
        read_scan(path)
    assert str(path) in str(err.value)
    scan = read_scan(path, units="mm")
    np.testing.assert_allclose(scan.points, room_m, atol=1e-9)
    assert read_scan(path, units="m").n_points == 200_000


def test_large_metric_site_is_not_taken_for_millimetres():
    """A 2.5 km corridor scanned in metres at 5 cm spacing: wide, but dense."""
    rng = np.random.default_rng(12)
    n = 400_000
    along = rng.uniform(0, 2500, n)
    p = np.column_stack([along, rng.uniform(0, 8, n), np.zeros(n)]) + UTM
    assert not looks_like_millimetres(p)[0]


# --- bad input -----------------------------------------------------------------------------------------------------

def _good_e57(path, n=60_000):
    """A valid single-scan E57 of ``n`` points (several data pages) to damage."""
    import pye57

    rng = np.random.default_rng(12)
    p = room_points(rng, n).astype(np.float32)
    e57 = pye57.E57(str(path), mode="w")
    e57.write_scan_raw({"cartesianX": p[:, 0], "cartesianY": p[:, 1], "cartesianZ": p[:, 2],
                        "intensity": rng.uniform(0.1, 0.9, n).astype(np.float32)}, name="good")
    e57.close()
    return path


def _bad_files(tmp_path):
    """name -> path of a file read_scan must refuse."""
    files = {}
    half = tmp_path / "half.e57"
    raw = _good_e57(tmp_path / "good.e57").read_bytes()
    half.write_bytes(raw[: len(raw) // 2])
    files["truncated e57"] = half
    flipped = bytearray(raw)
    flipped[len(raw) // 2: len(raw) // 2 + 64] = bytes(64)  # same length, a damaged data page
    files["corrupt e57 data page"] = tmp_path / "damaged.e57"
    files["corrupt e57 data page"].write_bytes(bytes(flipped))
    garbage = np.random.default_rng(0).integers(0, 256, 50_000, dtype=np.uint8).tobytes()
    for ext in ("e57", "ply", "pcd", "las", "xyz"):
        files[f"garbage {ext}"] = tmp_path / f"garbage.{ext}"
        files[f"garbage {ext}"].write_bytes(garbage)
    files["empty file"] = tmp_path / "empty.e57"
    files["empty file"].write_bytes(b"")
    files["unknown extension"] = tmp_path / "cloud.obj"
    files["unknown extension"].write_text("v 0 0 0\n")
    files["missing file"] = tmp_path / "does_not_exist.e57"
    files["header only"] = tmp_path / "header_only.csv"
    files["header only"].write_text("x,y,z\n")
    files["nan xyz"] = tmp_path / "nan.xyz"
    files["nan xyz"].write_text("1 2 3\n4 5 6\nnan 1 2\n")
    files["inf csv"] = tmp_path / "inf.csv"
    files["inf csv"].write_text("x,y,z\n1,2,3\n1,inf,2\n")
    files["ragged ascii"] = tmp_path / "ragged.txt"
    files["ragged ascii"].write_text("1 2 3\n4 5\n")
    files["two columns"] = tmp_path / "two.txt"
    files["two columns"].write_text("1 2\n3 4\n")
    files["text in numbers"] = tmp_path / "words.xyz"
    files["text in numbers"].write_text("1 2 3\n4 five 6\n")
    all_invalid = tmp_path / "all_invalid.e57"
    write_e57_nodes(all_invalid, [{"name": "x", "fields": {
        "cartesianX": np.zeros(10), "cartesianY": np.zeros(10), "cartesianZ": np.zeros(10),
        "cartesianInvalidState": np.full(10, 2, np.int8)}}])
    files["every point invalid"] = all_invalid
    nan_e57 = tmp_path / "nan.e57"
    write_e57_nodes(nan_e57, [{"name": "x", "fields": {
        "cartesianX": np.array([0.0, np.nan, 1.0]), "cartesianY": np.zeros(3), "cartesianZ": np.zeros(3)}}])
    files["nan e57"] = nan_e57
    return files


BAD = ["truncated e57", "corrupt e57 data page", "garbage e57", "garbage ply", "garbage pcd", "garbage las",
       "garbage xyz", "empty file", "unknown extension", "missing file", "header only", "nan xyz", "inf csv",
       "ragged ascii", "two columns", "text in numbers", "every point invalid", "nan e57"]


@pytest.mark.parametrize("case", BAD)
def test_bad_input_is_an_input_error_naming_the_file(tmp_path, case):
    path = _bad_files(tmp_path)[case]
    with pytest.raises(InputError) as err:
        read_scan(path)
    assert str(path) in str(err.value)
    if case.startswith("nan") or case.startswith("inf"):
        assert "NaN or infinite" in str(err.value)
    if case in ("ragged ascii", "text in numbers"):
        assert "line 2" in str(err.value)


@pytest.mark.parametrize("case", ["truncated e57", "garbage e57", "missing file", "nan xyz"])
def test_scan_info_bad_input_is_one_error_line(tmp_path, capsys, case):
    path = _bad_files(tmp_path)[case]
    assert main(["scan-info", str(path), "--json"]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and str(path) in lines[0]


# --- scan-info -----------------------------------------------------------------------------------------------------

def test_scan_info_json_pump(pump, capsys):
    assert main(["scan-info", str(pump), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert list(out) == ["points", "scans"]
    assert out["points"] == 155_201
    (entry,) = out["scans"]
    assert list(entry) == ["name", "points", "grid", "fields", "T_file_scan"]
    assert entry["name"] == "pumpA" and entry["points"] == 155_201 and entry["grid"] == [1074, 345]
    assert "intensity" in entry["fields"] and "rowIndex" in entry["fields"]
    assert entry["T_file_scan"] == {"xyz_m": [0.0, 0.0, 0.0], "quat_xyzw": [0.0, 0.0, 0.0, 1.0]}


def test_scan_info_table(pump, capsys):
    assert main(["scan-info", str(pump)]) == 0
    out = capsys.readouterr().out
    assert "155201 valid points in 1 scan(s)" in out and "1074 x 345" in out and "pumpA" in out


# --- CloudCompare picked points ------------------------------------------------------------------------------------

PICKS = np.array([[345678.123456789012, 5234567.987654321098, 312.5],
                  [345680.5, 5234570.25, 313.125],
                  [345675.000000000001, 5234565.75, 311.0625]])


def _pick_lines(fmt, kind, sep):
    lines = []
    for k, p in enumerate(PICKS):
        xyz = [fmt % v for v in p]
        lead = {"xyz": [], "index": [str(k)], "label": [f"Point #{k + 1}"]}[kind]
        lines.append(sep.join(lead + xyz))
    return lines


@pytest.mark.parametrize("fmt", ["%.12f", "%f"])
@pytest.mark.parametrize("kind", ["xyz", "index", "label"])
@pytest.mark.parametrize("sep", [",", " ", "\t", ";"], ids=["comma", "space", "tab", "semicolon"])
def test_cloudcompare_picks(tmp_path, fmt, kind, sep):
    path = tmp_path / "picks.txt"
    path.write_text("\n".join(_pick_lines(fmt, kind, sep)) + "\n")
    picks = read_picks(path)
    ids = [i for i, _ in picks]
    assert ids == {"xyz": ["P1", "P2", "P3"], "index": ["0", "1", "2"],
                   "label": ["Point #1", "Point #2", "Point #3"]}[kind]
    xyz = np.array([p for _, p in picks])
    assert xyz.dtype == np.float64
    assert np.abs(xyz - PICKS).max() < (1e-9 if fmt == "%.12f" else 1e-6)


def test_picks_csv_with_header(tmp_path):
    path = tmp_path / "targets.csv"
    path.write_text("id,x,y,z,sx,sy,sz\nF1,1.5,2.5,3.5,0.001,0.001,0.002\nT7,-1,0,1e-3,0,0,0\n")
    picks = read_picks(path)
    assert [i for i, _ in picks] == ["F1", "T7"]
    np.testing.assert_array_equal(picks[1][1], [-1.0, 0.0, 0.001])
    path.write_text("id,x,y,z\r\nA,1,2,3\r\n\r\nB,4,5,6\r\n")
    assert [i for i, _ in read_picks(path)] == ["A", "B"]


@pytest.mark.parametrize("content, line", [
    ("1,2,3\n4,5\n", 2), ("1,2,3\n4,x,6\n", 2), ("Point #1,1,2,3\nPoint #1,4,5,6\n", 2),
    ("id,x,y,z\nA,1,2,3\nB,1,2\n", 3), ("1,2,3\n\n7,8,inf\n", 3),
])
def test_picks_errors_name_file_and_line(tmp_path, content, line):
    path = tmp_path / "picks.txt"
    path.write_text(content)
    with pytest.raises(InputError) as err:
        read_picks(path)
    assert str(path) in str(err.value) and f"line {line}" in str(err.value)


def test_picks_missing_or_empty_file(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        read_picks(tmp_path / "nope.txt")
    (tmp_path / "empty.txt").write_text("\n")
    with pytest.raises(InputError, match="no picked point"):
        read_picks(tmp_path / "empty.txt")


def test_real_data_is_read_in_place_not_copied(pump, libe57):
    """Files from other projects stay in ../shared/realdata with their licences; no copy lives under tests/."""
    assert (pump.parent / "LICENSE_pye57_repo").is_file()
    assert (libe57 / "LICENSE").is_file() and (libe57 / "reference" / "README.md").is_file()
    assert not list(Path(__file__).parent.rglob("*.e57"))
