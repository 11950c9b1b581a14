"""Writers of simulated scans: E57 (organised, FARO-like, with per-scan poses) and binary PLY (float64).

Both write atomically: to a temporary file in the target's folder, then ``os.replace`` onto the target, so a reader
never sees a half-written file and a failed write leaves the previous file in place.

Why not ``pye57.E57.write_scan_raw`` (pye57 0.4.19): it stores cartesianX/Y/Z as single-precision floats (it has
``precision = E57_SINGLE`` hard-coded, about 4 um steps at 60 m), silently drops sphericalRange/Azimuth/Elevation and
sphericalInvalidState (accepted, never written), gives ``cartesianInvalidState`` the bounds of the data (a scan whose
points are all valid gets [0, 0]; all invalid fails on the default value 0), writes ``cartesianBounds`` as the pose
applied to the two box corners (not a bounding box once rotated, and in the wrong frame: E57 keeps them in the scan's
local frame), fails on a scan with no valid point, and writes no ``pointGroupingSchemes``. So the scan node is built
here with the libE57Format bindings that pye57 ships (``pye57.libe57``), following ASTM E2807 and what FARO SCENE
exports: points in column-major order (a column is one mirror sweep, top row first), ``groupingByLine`` on
``columnIndex``, invalid points written with zero coordinates. pye57 still writes the file header.
"""

from __future__ import annotations

import os
import tempfile
import uuid
from contextlib import contextmanager
from typing import Iterator, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from lasercal.geometry.pose import canonical_quat_xyzw, check_T, quat_wxyz_from_xyzw
from lasercal.sim.scanner import OrganisedScan

_E57_CHUNK_POINTS = 1 << 20
# pye57's buffer binding takes the buffer format character: "l" (numpy's int64 on Linux) is read as 32 bits there and
# interleaves zeros into the data, "q" (long long) is 64 bits everywhere; int32 ("i") is refused.
_E57_INT = np.dtype("q")


@contextmanager
def _atomic_target(path) -> Iterator[str]:
    """Yield a temporary path beside ``path``; on success move it onto ``path``, on failure remove it."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=".tmp", dir=folder)
    os.close(fd)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        try:
            os.remove(tmp)
        except FileNotFoundError:
            pass
        raise


# --- E57 ---------------------------------------------------------------------------------------------------------

def e57_pose_from_T(T_file_scan) -> tuple[np.ndarray, np.ndarray]:
    """(4, 4) ``T_file_scan`` -> E57 pose ``(rotation_wxyz (4,), translation (3,))``, float64, w >= 0."""
    T_file_scan = check_T(T_file_scan)
    quat_xyzw = canonical_quat_xyzw(Rotation.from_matrix(T_file_scan[:3, :3]).as_quat())
    return quat_wxyz_from_xyzw(quat_xyzw), T_file_scan[:3, 3].copy()


def write_e57(path, scans: Sequence[tuple[str, OrganisedScan, np.ndarray]], spherical: bool = True,
              coordinate_step_m: float | None = None) -> None:
    """Write organised scans to one E57 file, one ``data3D`` entry each.

    Parameters
    ----------
    path : target file (written atomically)
    scans : list of ``(name, scan, T_file_scan)``; ``T_file_scan`` (4, 4) float64 maps the scan's local points into
        the file frame (may be georeferenced, e.g. UTM: it is stored in float64 as the E57 ``pose``)

    Each scan holds, per grid cell (invalid cells included, with zero coordinates and range): cartesianX/Y/Z and
    sphericalRange/Azimuth/Elevation (float64, scanner-local frame, azimuth wrapped to [-pi, pi)), intensity
    (float32), rowIndex, columnIndex, cartesianInvalidState (0 valid, 2 = no return: the zero vector carries no
    direction) and sphericalInvalidState (0 valid, 1 = "direction valid, no range", which is what a no-return is).
    ``spherical=False`` leaves the spherical fields out (half the file size; most exports carry one of the two).
    ``coordinate_step_m`` (e.g. 1e-4) stores cartesianX/Y/Z as E57 scaled integers of that step, as scanner
    exports do (a third of the size; 0.1 mm steps are far below the 2 mm range noise); readers get float64 back.
    """
    import pye57  # heavy import kept local so that importing lasercal.sim stays quick

    if not scans:
        raise ValueError("write_e57: scans is empty; give at least one (name, OrganisedScan, T_file_scan)")
    checked = []
    for k, item in enumerate(scans):
        if len(item) != 3:
            raise ValueError(f"write_e57: scans[{k}] must be (name, OrganisedScan, T_file_scan), got {len(item)} items")
        name, scan, T_file_scan = item
        if not isinstance(scan, OrganisedScan):
            raise ValueError(f"write_e57: scans[{k}][1] is {type(scan).__name__}, expected OrganisedScan")
        checked.append((str(name), scan, check_T(T_file_scan)))

    with _atomic_target(path) as tmp:
        with pye57.E57(tmp, mode="w") as e57:
            for name, scan, T_file_scan in checked:
                _write_scan(e57, pye57.libe57, name, scan, T_file_scan, spherical, coordinate_step_m)


def _float_node(lib, imf, value, minimum=None, maximum=None, single=False):
    precision = lib.E57_SINGLE if single else lib.E57_DOUBLE
    lo = lib.E57_FLOAT_MIN if single else lib.E57_DOUBLE_MIN
    hi = lib.E57_FLOAT_MAX if single else lib.E57_DOUBLE_MAX
    return lib.FloatNode(imf, float(value), precision, float(lo if minimum is None else minimum),
                         float(hi if maximum is None else maximum))


def _structure(lib, imf, **children):
    node = lib.StructureNode(imf)
    for key, child in children.items():
        node.set(key, child)
    return node


def _write_scan(e57, lib, name: str, scan: OrganisedScan, T_file_scan: np.ndarray, spherical: bool = True,
                coordinate_step_m: float | None = None) -> None:
    imf = e57.image_file
    rows, cols = int(scan.rows), int(scan.cols)
    invalid = np.asarray(scan.invalid, dtype=bool)
    valid = ~invalid
    xyz_valid = scan.xyz[valid]
    range_valid = scan.range_m[valid]
    azimuth_wrapped = _wrap_pi(np.asarray(scan.azimuth_rad, dtype=np.float64))
    rotation_wxyz, translation = e57_pose_from_T(T_file_scan)

    node = lib.StructureNode(imf)
    node.set("guid", lib.StringNode(imf, "{%s}" % uuid.uuid4()))
    node.set("name", lib.StringNode(imf, name))
    node.set("description", lib.StringNode(imf, "lasercal simulated terrestrial laser scan"))
    node.set("sensorVendor", lib.StringNode(imf, "lasercal"))
    node.set("sensorModel", lib.StringNode(imf, "simulated FARO Focus3D class scanner"))
    node.set("pose", _structure(
        lib, imf,
        rotation=_structure(lib, imf, **{k: _float_node(lib, imf, v) for k, v in zip("wxyz", rotation_wxyz)}),
        translation=_structure(lib, imf, **{k: _float_node(lib, imf, v) for k, v in zip("xyz", translation)})))
    node.set("indexBounds", _structure(
        lib, imf, rowMinimum=lib.IntegerNode(imf, 0), rowMaximum=lib.IntegerNode(imf, rows - 1),
        columnMinimum=lib.IntegerNode(imf, 0), columnMaximum=lib.IntegerNode(imf, cols - 1),
        returnMinimum=lib.IntegerNode(imf, 0), returnMaximum=lib.IntegerNode(imf, 0)))
    node.set("intensityLimits", _structure(
        lib, imf, intensityMinimum=_float_node(lib, imf, 0.0), intensityMaximum=_float_node(lib, imf, 1.0)))
    if len(xyz_valid):
        # E57 keeps cartesianBounds in the scan's local frame (the pose is applied by readers)
        lo, hi = xyz_valid.min(axis=0), xyz_valid.max(axis=0)
        node.set("cartesianBounds", _structure(lib, imf, **{
            f"{a}{m}": _float_node(lib, imf, v) for a, l, h in zip("xyz", lo, hi)
            for m, v in (("Minimum", l), ("Maximum", h))}))
        node.set("sphericalBounds", _structure(
            lib, imf, rangeMinimum=_float_node(lib, imf, range_valid.min()),
            rangeMaximum=_float_node(lib, imf, range_valid.max()),
            elevationMinimum=_float_node(lib, imf, scan.elevation_rad[valid].min()),
            elevationMaximum=_float_node(lib, imf, scan.elevation_rad[valid].max()),
            azimuthStart=_float_node(lib, imf, azimuth_wrapped[valid].min()),
            azimuthEnd=_float_node(lib, imf, azimuth_wrapped[valid].max())))

    # point record: what every cell holds (prototype bounds from the data, zeros of invalid cells included)
    xyz_lo = np.minimum(scan.xyz.reshape(-1, 3).min(axis=0), 0.0) if rows * cols else np.zeros(3)
    xyz_hi = np.maximum(scan.xyz.reshape(-1, 3).max(axis=0), 0.0) if rows * cols else np.zeros(3)
    range_hi = max(float(np.max(scan.range_m, initial=0.0)), 0.0)
    if coordinate_step_m:
        step = float(coordinate_step_m)
        record = {f"cartesian{a}": lib.ScaledIntegerNode(imf, 0, int(np.floor(xyz_lo[k] / step)) - 1,
                                                        int(np.ceil(xyz_hi[k] / step)) + 1, step, 0.0)
                  for k, a in enumerate("XYZ")}
    else:
        record = {f"cartesian{a}": _float_node(lib, imf, 0.0, xyz_lo[k], xyz_hi[k]) for k, a in enumerate("XYZ")}
    if spherical:
        record.update(
            sphericalRange=_float_node(lib, imf, 0.0, 0.0, range_hi),
            sphericalAzimuth=_float_node(lib, imf, 0.0, -np.pi, np.pi),
            sphericalElevation=_float_node(lib, imf, 0.0, -np.pi / 2, np.pi / 2))
    record.update(
        intensity=_float_node(lib, imf, 0.0, 0.0, 1.0, single=True),
        rowIndex=lib.IntegerNode(imf, 0, 0, max(rows - 1, 0)),
        columnIndex=lib.IntegerNode(imf, 0, 0, max(cols - 1, 0)),
        cartesianInvalidState=lib.IntegerNode(imf, 0, 0, 2))
    if spherical:
        record.update(sphericalInvalidState=lib.IntegerNode(imf, 0, 0, 2))
    proto = _structure(lib, imf, **record)
    points = lib.CompressedVectorNode(imf, proto, lib.VectorNode(imf, True))
    node.set("points", points)

    # FARO-style grouping: one line group per column, in the column-major point order written below
    group_proto = _structure(
        lib, imf, idElementValue=lib.IntegerNode(imf, 0, 0, max(cols - 1, 0)),
        startPointIndex=lib.IntegerNode(imf, 0, 0, max(rows * cols - 1, 0)),
        pointCount=lib.IntegerNode(imf, 0, 0, rows))
    groups = lib.CompressedVectorNode(imf, group_proto, lib.VectorNode(imf, True))
    node.set("pointGroupingSchemes", _structure(
        lib, imf, groupingByLine=_structure(lib, imf, idElementName=lib.StringNode(imf, "columnIndex"),
                                            groups=groups)))
    e57.data3d.append(node)

    fields = {
        "cartesianX": np.float64, "cartesianY": np.float64, "cartesianZ": np.float64,
        "sphericalRange": np.float64, "sphericalAzimuth": np.float64, "sphericalElevation": np.float64,
        "intensity": np.float32, "rowIndex": _E57_INT, "columnIndex": _E57_INT,
        "cartesianInvalidState": np.int8, "sphericalInvalidState": np.int8,
    }
    if not spherical:
        for k in ("sphericalRange", "sphericalAzimuth", "sphericalElevation", "sphericalInvalidState"):
            del fields[k]
    cols_per_chunk = max(1, _E57_CHUNK_POINTS // max(rows, 1))
    capacity = cols_per_chunk * rows
    buffers_np = {k: np.zeros(capacity, dtype=t) for k, t in fields.items()}
    buffers = lib.VectorSourceDestBuffer()
    for k, arr in buffers_np.items():
        buffers.append(lib.SourceDestBuffer(imf, k, arr, capacity, True, True))
    writer = points.writer(buffers)
    try:
        row_index = np.arange(rows, dtype=_E57_INT)
        for c0 in range(0, cols, cols_per_chunk):
            c1 = min(cols, c0 + cols_per_chunk)
            m = (c1 - c0) * rows

            def column_major(a):  # (rows, c1-c0, ...) -> (m, ...), column by column, top row first
                return np.swapaxes(a[:, c0:c1], 0, 1).reshape(m, *a.shape[2:])

            xyz = column_major(scan.xyz)
            inv = column_major(invalid).astype(np.int8)
            buffers_np["cartesianX"][:m] = xyz[:, 0]
            buffers_np["cartesianY"][:m] = xyz[:, 1]
            buffers_np["cartesianZ"][:m] = xyz[:, 2]
            if spherical:
                buffers_np["sphericalRange"][:m] = column_major(scan.range_m)
                buffers_np["sphericalAzimuth"][:m] = column_major(azimuth_wrapped)
                buffers_np["sphericalElevation"][:m] = column_major(scan.elevation_rad)
                buffers_np["sphericalInvalidState"][:m] = inv
            buffers_np["intensity"][:m] = column_major(scan.intensity)
            buffers_np["rowIndex"][:m] = np.tile(row_index, c1 - c0)
            buffers_np["columnIndex"][:m] = np.repeat(np.arange(c0, c1, dtype=_E57_INT), rows)
            buffers_np["cartesianInvalidState"][:m] = 2 * inv
            writer.write(m)
    finally:
        writer.close()

    if cols:
        g = {"idElementValue": np.arange(cols, dtype=_E57_INT),
             "startPointIndex": (np.arange(cols) * rows).astype(_E57_INT),
             "pointCount": np.full(cols, rows, dtype=_E57_INT)}
        gbuf = lib.VectorSourceDestBuffer()
        for k, arr in g.items():
            gbuf.append(lib.SourceDestBuffer(imf, k, arr, cols, True, True))
        gwriter = groups.writer(gbuf)
        try:
            gwriter.write(cols)
        finally:
            gwriter.close()


def _wrap_pi(angle_rad: np.ndarray) -> np.ndarray:
    """Angles wrapped into [-pi, pi)."""
    return (angle_rad + np.pi) % (2 * np.pi) - np.pi


# --- PLY ---------------------------------------------------------------------------------------------------------

def write_ply(path, points, intensity=None) -> None:
    """Write points as a binary little-endian PLY with double x, y, z (float32 loses millimetres at UTM scale).

    points : (N, 3) float64 valid points, in whatever frame the caller wants the file in
    intensity : optional (N,) values, stored as a float ``intensity`` property
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{points.shape=} but expected (N, 3)")
    if not np.all(np.isfinite(points)):
        raise ValueError("write_ply: points contain NaN or inf; pass only valid points (e.g. scan.valid_points())")
    dtype = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    if intensity is not None:
        intensity = np.asarray(intensity, dtype=np.float32).reshape(-1)
        if intensity.shape != (len(points),):
            raise ValueError(f"{intensity.shape=} but expected ({len(points)},) to match points")
        dtype.append(("intensity", "<f4"))
    record = np.empty(len(points), dtype=dtype)
    record["x"], record["y"], record["z"] = points.T
    if intensity is not None:
        record["intensity"] = intensity
    ply_type = {"<f8": "double", "<f4": "float"}
    header = ["ply", "format binary_little_endian 1.0", "comment written by lasercal",
              f"element vertex {len(points)}"]
    header += [f"property {ply_type[t]} {name}" for name, t in dtype]
    header += ["end_header"]
    with _atomic_target(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(("\n".join(header) + "\n").encode("ascii"))
            f.write(record.tobytes())
