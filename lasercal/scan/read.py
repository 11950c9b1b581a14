"""Read a terrestrial laser scan from any of the formats lasercal accepts, behind one function: :func:`read_scan`.

Formats (chosen by the file extension):

- ``.e57`` (ASTM E2807) through pye57's bindings of libE57Format: every scan (``data3D`` entry) in the file, each
  with its pose applied (``p_file = R(q) p_scan + t``, quaternion stored w, x, y, z, read by name), points whose
  ``cartesianInvalidState`` (or ``sphericalInvalidState``) is not 0 dropped, the scanner's row/column grid kept,
  spherical-only scans converted to cartesian (azimuth from +x about +z, elevation from the xy plane).
- ``.ply`` and ``.pcd`` through open3d's tensor API (float64 kept; an intensity attribute kept; a PCD with
  ``HEIGHT > 1`` keeps its organised grid and its NaN "no return" points are dropped, as PCL's ``is_dense: false``
  intends).
- ``.las`` and ``.laz`` through laspy (scaled coordinates in float64).
- ``.xyz``, ``.txt`` and ``.csv``: ASCII, one point a line, ``x y z [intensity]`` separated by spaces, tabs, commas
  or semicolons, with an optional header line naming the columns (``x,y,z,intensity``, CloudCompare's ``//X,Y,Z``).

All coordinates are float64 in the file frame (the scan frame of lasercal, FORMATS.md): georeferenced files (UTM
eastings of hundreds of km) keep millimetres. Intensity is float32 normalised to about [0, 1] (see
:func:`normalise_intensity`); colour is uint8 RGB.

Every problem with the input raises :class:`lasercal.errors.InputError` naming the file and the fix: missing file,
unknown extension, unreadable or truncated file, no valid point, NaN or infinite coordinates, and a scan that is
evidently in millimetres (see :func:`looks_like_millimetres`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ..errors import InputError
from ..model.files import check_regular
from . import limits

SCAN_EXTENSIONS = (".e57", ".ply", ".pcd", ".las", ".laz", ".xyz", ".txt", ".csv")
"""File extensions :func:`read_scan` reads (lower case)."""

UNITS = ("auto", "m", "mm")
"""Values of ``read_scan(units=...)``."""

Progress = Callable[[int, int], None]
"""``progress(records_done, records_total)``, called while a scan is read."""

_E57_CHUNK = 1 << 16  # records read per libE57 call: bounds the scratch memory to ~6 MB whatever the scan size
# (measured: 1 << 20 read no faster, on 1.4 M and 17 M points, and its ~100 MB of scratch, kept by the allocator
# after the read, was 2.5x the raw arrays of a 1.4 M-point scan)
_IMAGE_CELLS_PER_RECORD = 4
"""Grid images are built for grids of at most this many cells per record read (plus a million): bogus index bounds
(a grid of 10^9 cells for a thousand points) must not allocate gigabytes."""


# --- data --------------------------------------------------------------------------------------------------------

@dataclass
class GridImages:
    """The scanner's organised grid as images, built while the file is read (E57 with ``indexBounds``, organised
    PCD) or from the grid indices afterwards.

    Attributes
    ----------
    index : (rows, cols) int32
        Index of the point (into the part's ``points``) in each cell, -1 where the cell has no valid return.
    range_m : (rows, cols) float32
        Range of that point from the scanner (the origin of ``T_file_scan``), metres; NaN where no return.
        float32 holds 0.1 mm at 1 km: far below any scanner's noise, at half the memory.
    intensity : (rows, cols) float32 or None
        Normalised intensity of that point; NaN where no return.
    """

    index: np.ndarray
    range_m: np.ndarray
    intensity: np.ndarray | None

    @classmethod
    def empty(cls, shape, has_intensity: bool) -> "GridImages":
        return cls(index=np.full(shape, -1, dtype=np.int32), range_m=np.full(shape, np.nan, dtype=np.float32),
                   intensity=np.full(shape, np.nan, dtype=np.float32) if has_intensity else None)

    @classmethod
    def from_points(cls, shape, row, col, range_m, intensity=None) -> "GridImages":
        """Images of points at grid cells ``(row, col)`` (N,) with ranges ``range_m`` (N,) (and intensities)."""
        images = cls.empty(tuple(int(v) for v in shape), intensity is not None)
        images.index[row, col] = np.arange(len(row), dtype=np.int32)
        images.range_m[row, col] = range_m
        if intensity is not None:
            images.intensity[row, col] = intensity
        return images

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.index.shape)


@dataclass
class ScanPart:
    """One scan (one scanner set-up) of a scan file.

    Attributes
    ----------
    name : str
        The scan's name in the file (E57 ``data3D[i]/name``), else ``scan<i>`` or the file stem.
    points : (N, 3) float64
        Valid points in the FILE frame (the part's pose already applied), metres.
    intensity : (N,) float32 or None
        Normalised intensity, about [0, 1].
    color : (N, 3) uint8 or None
        RGB.
    row, col : (N,) int32 or None
        Position of each point in the scanner's organised grid, 0-based (E57 ``rowIndex - rowMinimum``).
    grid : (rows, cols) or None
        Size of the organised grid (E57 ``indexBounds``, else the largest index + 1).
    T_file_scan : (4, 4) float64
        Maps points in the scanner's own frame into the file frame (E57 ``pose``; identity when absent).
    fields : list of str
        The per-point fields the file stores for this scan, under the file's own names.
    images : GridImages or None
        Index, range and intensity images of an organised part, built by the reader (None when unorganised, or
        for a part made by hand: the detector then builds them).
    """

    name: str
    points: np.ndarray
    intensity: np.ndarray | None
    color: np.ndarray | None
    row: np.ndarray | None
    col: np.ndarray | None
    grid: tuple[int, int] | None
    T_file_scan: np.ndarray
    fields: list[str] = field(default_factory=list)
    images: GridImages | None = None

    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])

    @property
    def is_organised(self) -> bool:
        return self.grid is not None and self.row is not None and self.col is not None

    def organised(self) -> tuple[np.ndarray, np.ndarray]:
        """``(row, col)``: (N,) int32 grid indices of the points, raising ``ValueError`` for an unorganised scan."""
        if not self.is_organised:
            raise ValueError(f"scan {self.name!r} has no organised grid (no rowIndex/columnIndex)")
        return self.row, self.col

    def to_grid(self, values, fill=np.nan) -> np.ndarray:
        """Arrange per-point ``values`` (N, ...) into the scanner's grid: (rows, cols, ...), ``fill`` where no point."""
        row, col = self.organised()
        values = np.asarray(values)
        if values.shape[0] != self.n_points:
            raise ValueError(f"values.shape={values.shape} but expected ({self.n_points}, ...)")
        dtype = np.result_type(values.dtype, fill)  # NumPy 2 promotion: float32 + nan -> float32, int + nan -> float64
        image = np.full(self.grid + values.shape[1:], fill, dtype=dtype)
        image[row, col] = values
        return image


@dataclass
class Scan:
    """Everything read from one scan file.

    Attributes
    ----------
    path : str
        The file read.
    points : (N, 3) float64
        Valid points of every part, concatenated in part order, file frame, metres.
    intensity : (N,) float32 or None
        Present when every part has intensity.
    color : (N, 3) uint8 or None
        Present when every part has colour.
    parts : list of ScanPart
        One per scan in the file; ``parts[i].points`` is a view into ``points`` (no copy).
    """

    path: str
    points: np.ndarray
    intensity: np.ndarray | None
    color: np.ndarray | None
    parts: list[ScanPart]

    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])

    def part_slices(self) -> list[slice]:
        """Where each part's points lie in :attr:`points`."""
        out, start = [], 0
        for part in self.parts:
            out.append(slice(start, start + part.n_points))
            start += part.n_points
        return out

    def organised(self, i: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """``(row, col)`` grid indices of part ``i``'s points (see :meth:`ScanPart.organised`)."""
        return self.parts[i].organised()


# --- entry point -------------------------------------------------------------------------------------------------

def read_scan(path, progress: Progress | None = None, *, units: str = "auto") -> Scan:
    """Read a laser scan file into a :class:`Scan`.

    Parameters
    ----------
    path : str or Path
        ``.e57``, ``.ply``, ``.pcd``, ``.las``, ``.laz``, ``.xyz``, ``.txt`` or ``.csv``.
    progress : callable, optional
        ``progress(records_done, records_total)``, called as the file is read.
    units : {"auto", "m", "mm"}
        Units of the file's coordinates. ``"auto"`` (default) expects metres and raises ``InputError`` when the
        scan is evidently in millimetres (:func:`looks_like_millimetres`); ``"m"`` skips that check; ``"mm"``
        divides coordinates and pose translations by 1000.

    Returns
    -------
    Scan
        Valid points only, float64, in the file frame.
    """
    if units not in UNITS:
        raise ValueError(f"units={units!r} but expected one of {UNITS}")
    path = Path(path)
    if not path.exists():
        raise InputError("no such file", path=str(path), fix="check the path (scan.file is relative to session.yaml)")
    if path.is_dir():
        raise InputError("is a directory, not a scan file", path=str(path),
                         fix=f"give a scan file ({', '.join(SCAN_EXTENSIONS)})")
    check_regular(path, "scan")
    ext = path.suffix.lower()
    readers = {".e57": _read_e57, ".ply": _read_open3d, ".pcd": _read_open3d, ".las": _read_las, ".laz": _read_las,
               ".xyz": _read_ascii, ".txt": _read_ascii, ".csv": _read_ascii}
    if ext not in readers:
        raise InputError(f"unknown scan file extension {path.suffix!r}", path=str(path),
                         fix=f"export the scan as one of {', '.join(SCAN_EXTENSIONS)}")
    if path.stat().st_size == 0:
        raise InputError("file is empty (0 bytes)", path=str(path), fix="re-export the scan")
    scan = readers[ext](path, progress)
    _check_points(scan, units)
    return scan


# --- checks ------------------------------------------------------------------------------------------------------

def _check_points(scan: Scan, units: str) -> None:
    path = scan.path
    if scan.n_points == 0:
        raise InputError("the scan has no valid point", path=path,
                         fix="re-export it with its points (every point is empty or flagged invalid)")
    # A sum is finite iff every term is (barring overflow past 1e308): no (N, 3) bool temporary for 40 M points.
    if not np.isfinite(np.add.reduce(scan.points, axis=None)):
        bad = np.flatnonzero(~np.isfinite(scan.points).all(axis=1))
        raise InputError(f"{bad.size} point(s) have NaN or infinite coordinates (first at point index {bad[0]}: "
                         f"{scan.points[bad[0]].tolist()})", path=path,
                         fix="remove them or flag them invalid (E57 cartesianInvalidState) when exporting")
    if units == "mm":
        for part in scan.parts:
            part.T_file_scan = part.T_file_scan.copy()
            part.T_file_scan[:3, 3] *= 1e-3
        scan.points *= 1e-3  # in place: the parts are views
        for part in scan.parts:
            if part.images is not None:
                part.images.range_m *= np.float32(1e-3)
    elif units == "auto":
        is_mm, extent, spacing = looks_like_millimetres(scan.points)
        if is_mm:
            raise InputError(f"the coordinates look like millimetres (extent {extent:.0f} units, median point "
                             f"spacing {spacing:.2g} units; lasercal expects metres)", path=path,
                             fix="export the scan in metres, or read it with units='mm' (--units mm); "
                                 "units='m' skips this check")


MM_EXTENT_MIN = 2000.0
"""Extent (file units) above which a terrestrial scan cannot be in metres unless its points are dense."""
MM_SPACING_MIN = 0.5
"""Median nearest-neighbour spacing (file units) above which such a wide scan is taken to be in millimetres."""
_MM_EXTENT_SAMPLE = 100_000
"""Points sampled for the robust extent of :func:`looks_like_millimetres`."""


def looks_like_millimetres(points, *, seed: int = 0) -> tuple[bool, float, float]:
    """Decide whether a terrestrial scan is stored in millimetres rather than metres.

    Rule: millimetres when the robust extent exceeds 2000 units AND the median nearest-neighbour spacing exceeds
    0.5 units. The *extent* (diagonal of the 0.1-99.9 percentile box) is used, not the coordinates: georeferenced
    scans have huge coordinates (UTM eastings of 300 km) but a small extent. A terrestrial scanner in metres spans
    at most a few hundred metres (FARO Focus3D: 120-350 m range) with point spacings of 1-50 mm; the same scan in
    millimetres spans 2 000-700 000 units with spacings of 1-50 units. A metric scan wider than 2 km would need
    spacings above 0.5 m, sparser than any TLS export, to be flagged.

    The spacing is estimated from a random subsample of at most 100 000 points (scipy KD-tree) and scaled to the
    full density by ``sqrt(n_sample / n)`` (points on surfaces), so the check costs well under a second for 40 M
    points.

    Returns
    -------
    (is_millimetres, extent, median_spacing) in file units.
    """
    points = np.asarray(points)
    n = points.shape[0]
    if n < 2:
        return False, 0.0, 0.0
    rng = np.random.default_rng(seed)
    # 100 000 points put 100 in each 0.1 % tail: the extent to a fraction of a percent, in ~5 ms at any size
    sample = points[rng.integers(0, n, _MM_EXTENT_SAMPLE)] if n > _MM_EXTENT_SAMPLE else points
    lo, hi = np.percentile(sample, [0.1, 99.9], axis=0)
    extent = float(np.linalg.norm(hi - lo))
    if extent <= MM_EXTENT_MIN:
        return False, extent, float("nan")
    from scipy.spatial import cKDTree

    m = min(n, 100_000)
    sample = points[np.sort(rng.choice(n, m, replace=False))] if m < n else points
    # Coordinates relative to the sample's first point: keeps the KD-tree exact for UTM-sized coordinates.
    local = sample - sample[0]
    dist, _ = cKDTree(local).query(local, k=2)
    spacing = float(np.median(dist[:, 1]) * np.sqrt(local.shape[0] / n))
    return bool(spacing > MM_SPACING_MIN), extent, spacing


def normalise_intensity(values) -> np.ndarray:
    """Intensity of any scale -> float32 of about [0, 1].

    Values already in [0, 1] are kept; non-negative integer counts are divided by the full scale of the smallest
    of 8, 12 or 16 bits that holds them (LAS stores 16-bit, many exporters 8- or 12-bit); anything else (FARO's
    signed reflectance, dB) is mapped linearly from its [min, max] onto [0, 1]. Only relative intensity matters to
    lasercal (target edges), never its absolute value.
    """
    v = np.asarray(values)
    if v.size == 0:
        return v.astype(np.float32)
    scale, offset = _intensity_affine(v, np.issubdtype(v.dtype, np.integer))
    out = v.astype(np.float32, copy=True)
    _apply_affine(out, scale, offset)
    return out


def _intensity_affine(v: np.ndarray, is_integer: bool) -> tuple[float, float]:
    """``(scale, offset)`` of :func:`normalise_intensity` for values ``v``: normalised = v * scale + offset.
    ``is_integer``: the values are known to be integer counts (else they are tested)."""
    if v.size == 0:
        return 1.0, 0.0
    lo, hi = float(v.min()), float(v.max())
    if lo >= 0.0 and hi <= 1.0:
        return 1.0, 0.0
    if lo >= 0 and (is_integer or bool(np.all(np.mod(v, 1) == 0))):
        for full in (255.0, 4095.0, 65535.0):
            if hi <= full:
                return 1.0 / full, 0.0
    if hi == lo:
        return 0.0, 0.0
    return 1.0 / (hi - lo), -lo / (hi - lo)


def _apply_affine(values: np.ndarray, scale: float, offset: float) -> None:
    """``values = values * scale + offset`` in place (float32 arrays; NaN stays NaN)."""
    if scale != 1.0:
        values *= np.float32(scale)
    if offset != 0.0:
        values += np.float32(offset)


def _color_uint8(rgb, full_scale: float | None = None) -> np.ndarray:
    """(N, 3) colour of any integer or float scale -> uint8."""
    rgb = np.asarray(rgb)
    if rgb.dtype == np.uint8:
        return rgb
    if np.issubdtype(rgb.dtype, np.floating) and full_scale is None and rgb.size and float(rgb.max()) <= 1.0:
        full_scale = 1.0
    if full_scale is None:
        full_scale = 255.0 if (rgb.size == 0 or float(rgb.max()) <= 255) else 65535.0
    return np.clip(np.rint(rgb * (255.0 / full_scale)), 0, 255).astype(np.uint8)


def _single_part_scan(path: Path, part: ScanPart) -> Scan:
    return Scan(path=str(path), points=part.points, intensity=part.intensity, color=part.color, parts=[part])


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip() or type(exc).__name__
    return text.splitlines()[0].strip()


# --- E57 ---------------------------------------------------------------------------------------------------------

def _e57_number(node) -> float:
    """Value of an E57 Float, Integer or ScaledInteger node."""
    if hasattr(node, "scaledValue"):
        return float(node.scaledValue())
    return float(node.value())


def _e57_child_number(struct, name: str) -> float | None:
    return _e57_number(struct[name]) if struct.isDefined(name) else None


def e57_T_file_scan(scan_node) -> np.ndarray:
    """(4, 4) pose of an E57 ``data3D`` entry, read by name: ``rotation {w, x, y, z}``, ``translation {x, y, z}``.

    Absent pose, rotation or translation mean identity, as the standard says. Read by name, not by child order:
    pye57 releases differ in what ``ScanHeader.rotation`` returns, and child order is the writer's choice.
    """
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    if not scan_node.isDefined("pose"):
        return T
    pose = scan_node["pose"]
    if pose.isDefined("rotation"):
        rot = pose["rotation"]
        quat_wxyz = np.array([_e57_child_number(rot, k) or 0.0 for k in "wxyz"])
        norm = np.linalg.norm(quat_wxyz)
        if not np.isfinite(norm) or norm < 1e-9:
            raise ValueError(f"pose rotation quaternion (w, x, y, z)={quat_wxyz.tolist()} has zero norm")
        w, x, y, z = quat_wxyz / norm
        T[:3, :3] = Rotation.from_quat([x, y, z, w]).as_matrix()
    if pose.isDefined("translation"):
        tr = pose["translation"]
        T[:3, 3] = [_e57_child_number(tr, k) or 0.0 for k in "xyz"]
    return T


def _e57_limits(scan_node, proto, limits_name: str, lo_name: str, hi_name: str, field_name: str):
    """``(lo, hi)`` of a field from the scan's ``*Limits`` structure, else from its prototype node's bounds."""
    if scan_node.isDefined(limits_name):
        limits = scan_node[limits_name]
        lo, hi = _e57_child_number(limits, lo_name), _e57_child_number(limits, hi_name)
        if lo is not None and hi is not None and hi > lo:
            return lo, hi
    node = proto[field_name]
    if hasattr(node, "scaledMinimum"):
        lo, hi = float(node.scaledMinimum()), float(node.scaledMaximum())
    elif hasattr(node, "minimum"):
        lo, hi = float(node.minimum()), float(node.maximum())
    else:
        return None
    if not (np.isfinite(lo) and np.isfinite(hi)) or hi <= lo or hi - lo > 1e30:  # FloatNode default: +-DBL_MAX
        return None
    return lo, hi


def _e57_grid(scan_node, row_max: int, col_max: int) -> tuple[tuple[int, int], int, int]:
    """``((rows, cols), row0, col0)`` from ``indexBounds`` (else the largest index read + 1)."""
    row0 = col0 = 0
    rows, cols = row_max + 1, col_max + 1
    if scan_node.isDefined("indexBounds"):
        ib = scan_node["indexBounds"]
        r_lo, r_hi = _e57_child_number(ib, "rowMinimum"), _e57_child_number(ib, "rowMaximum")
        c_lo, c_hi = _e57_child_number(ib, "columnMinimum"), _e57_child_number(ib, "columnMaximum")
        if r_lo is not None and r_hi is not None and c_lo is not None and c_hi is not None:
            row0, col0 = int(r_lo), int(c_lo)
            rows = max(int(r_hi) - row0 + 1, row_max - row0 + 1)
            cols = max(int(c_hi) - col0 + 1, col_max - col0 + 1)
    return (rows, cols), row0, col0


def _read_e57(path: Path, progress: Progress | None) -> Scan:
    try:
        import pye57
        from pye57 import libe57
    except ImportError as exc:  # pragma: no cover - a declared dependency
        raise InputError("reading E57 needs pye57", path=str(path), fix="pip install pye57") from exc
    errors = (libe57.E57Exception, RuntimeError, ValueError, OSError, IndexError, TypeError)
    try:
        e57 = pye57.E57(str(path), mode="r")
    except errors as exc:
        raise InputError(f"not a readable E57 file ({_first_line(exc)})", path=str(path),
                         fix="the file is truncated or corrupt: copy or export it again") from None
    try:
        return _read_e57_scans(e57, path, progress, libe57)
    except InputError:
        raise
    except errors as exc:
        raise InputError(f"corrupt E57 file ({_first_line(exc)})", path=str(path),
                         fix="the file is truncated or corrupt: copy or export it again") from None
    finally:
        e57.close()


def _read_e57_scans(e57, path: Path, progress: Progress | None, libe57) -> Scan:
    root = e57.root
    data3d = root["data3D"] if root.isDefined("data3D") else None
    n_scans = len(data3d) if data3d is not None else 0
    if n_scans == 0:
        n_images = len(root["images2D"]) if root.isDefined("images2D") else 0
        raise InputError(f"the E57 file holds no 3D scan (data3D is empty; {n_images} image(s))", path=str(path),
                         fix="export the point cloud into the E57 file, not only images")
    nodes = [data3d[i] for i in range(n_scans)]
    counts = [int(node["points"].childCount()) for node in nodes]
    total = sum(counts)
    limits.check_e57_counts(path, [libe57.StructureNode(n["points"].prototype()) for n in nodes], counts)
    # One array for the points of every scan, filled in place and shrunk to the valid points at the end: the
    # concatenated cloud costs no copy, and the parts are views into it.
    points = np.empty((total, 3), dtype=np.float64)
    start, done = 0, 0
    pieces = []
    for i, node in enumerate(nodes):
        piece, n_valid = _read_e57_scan(node, i, path, points[start:start + counts[i]], libe57,
                                        progress, done, total)
        pieces.append((piece, start, n_valid))
        start += counts[i]
        done += counts[i]
    # Compact: move each scan's valid block next to the previous one (a no-op when nothing is invalid).
    write = 0
    for _piece, begin, n_valid in pieces:
        if begin != write:
            points[write:write + n_valid] = points[begin:begin + n_valid]
        write += n_valid
    if write != total:
        points.resize((write, 3), refcheck=False)  # realloc: shrinks in place, no copy of 40 M points
    parts, offset = [], 0
    for piece, _, n_valid in pieces:
        piece["points"] = points[offset:offset + n_valid]
        offset += n_valid
        parts.append(ScanPart(**piece))
    return _combine_parts(path, points, parts)


def _combine_parts(path: Path, points: np.ndarray, parts: list[ScanPart]) -> Scan:
    if len(parts) == 1:
        return Scan(path=str(path), points=points, intensity=parts[0].intensity, color=parts[0].color, parts=parts)
    intensity = (np.concatenate([p.intensity for p in parts])
                 if all(p.intensity is not None for p in parts) else None)
    color = np.concatenate([p.color for p in parts]) if all(p.color is not None for p in parts) else None
    return Scan(path=str(path), points=points, intensity=intensity, color=color, parts=parts)


def _read_e57_scan(node, index: int, path: Path, out: np.ndarray, libe57, progress, done: int, total: int):
    """Read ``data3D[index]`` into ``out`` (its first ``n_valid`` rows); return the part's other data and n_valid.

    One pass over the file in chunks of ``_E57_CHUNK`` records, at the speed of libE57's own decoding: each chunk is
    decoded into reused field buffers of the narrowest type the binding accepts (coordinates as three contiguous
    float64 rows, intensity float32, indices uint16 when the grid allows it, states int8), the valid records are
    compressed out, turned into the file frame with one (3, 3) @ (3, m) product (BLAS on contiguous rows, ~4x an
    (m, 3) @ (3, 3) one) written straight into ``out``, and, for an organised scan whose ``indexBounds`` are known,
    scattered into the grid images (:class:`GridImages`: point index, range from the scanner, intensity) in the same
    pass. Nothing scan-sized is allocated beyond the outputs.
    """
    from pye57.utils import get_fields

    name = node["name"].value() if node.isDefined("name") else f"scan{index}"
    points_node = node["points"]
    proto = libe57.StructureNode(points_node.prototype())
    fields = list(get_fields(proto))
    n = int(points_node.childCount())
    T_file_scan = e57_T_file_scan(node)
    if {"cartesianX", "cartesianY", "cartesianZ"} <= set(fields):
        coord_fields, spherical = ("cartesianX", "cartesianY", "cartesianZ"), False
        state_field = "cartesianInvalidState" if "cartesianInvalidState" in fields else None
    elif {"sphericalRange", "sphericalAzimuth", "sphericalElevation"} <= set(fields):
        coord_fields, spherical = ("sphericalRange", "sphericalAzimuth", "sphericalElevation"), True
        state_field = "sphericalInvalidState" if "sphericalInvalidState" in fields else None
    else:
        raise InputError(f"scan {index} ({name!r}) has neither cartesianX/Y/Z nor sphericalRange/Azimuth/Elevation "
                         f"(fields: {fields})", path=str(path), fix="export the scan with point coordinates")
    if state_field is None and "cartesianInvalidState" in fields:
        state_field = "cartesianInvalidState"
    has_intensity = "intensity" in fields
    has_color = {"colorRed", "colorGreen", "colorBlue"} <= set(fields)
    has_grid = {"rowIndex", "columnIndex"} <= set(fields)

    chunk = max(1, min(n, _E57_CHUNK))
    imf = node.destImageFile()
    buffers = libe57.VectorSourceDestBuffer()

    def add(field_name, array, stride=0):
        # pye57's binding maps the buffer format to a C type itself: 'q' (long long) is int64; numpy's int64 on
        # Linux is 'l', which the binding takes for int32 - hence np.longlong, never np.int64.
        buffers.append(libe57.SourceDestBuffer(imf, field_name, array, chunk, True, True, stride))

    coords = np.empty((3, chunk), dtype=np.float64)  # one contiguous row per coordinate
    for k, f in enumerate(coord_fields):
        add(f, coords[k])
    state = None
    if state_field is not None:
        state = np.empty(chunk, dtype=np.int8)
        add(state_field, state)
    inten_limits = None
    if has_intensity:
        inten_raw = np.empty(chunk, dtype=np.float32)
        add("intensity", inten_raw)
        intensity = np.empty(n, dtype=np.float32)
        inten_limits = _e57_limits(node, proto, "intensityLimits", "intensityMinimum", "intensityMaximum",
                                   "intensity")
    if has_color:
        rgb_raw = np.empty((chunk, 3), dtype=np.longlong)
        for k, f in enumerate(("colorRed", "colorGreen", "colorBlue")):
            add(f, rgb_raw[:, k], rgb_raw.strides[0])
        color = np.empty((n, 3), dtype=np.uint8)
        color_limits = _e57_limits(node, proto, "colorLimits", "colorRedMinimum", "colorRedMaximum", "colorRed")
        color_full = color_limits[1] if color_limits is not None else 255.0  # 16-bit colour (las2e57): 65535
    images = None
    if has_grid:
        bounds = _e57_index_bounds(node)
        narrow = bounds is not None and max(bounds[1], bounds[3]) < 65536 and min(bounds[0], bounds[2]) >= 0
        rc_type = np.uint16 if narrow else np.longlong
        rc_raw = np.empty((2, chunk), dtype=rc_type)
        add("rowIndex", rc_raw[0])
        add("columnIndex", rc_raw[1])
        row = np.empty(n, dtype=np.int32)
        col = np.empty(n, dtype=np.int32)
        if bounds is not None:
            shape = (bounds[1] - bounds[0] + 1, bounds[3] - bounds[2] + 1)
            if 0 < shape[0] * shape[1] <= _IMAGE_CELLS_PER_RECORD * n + 1_000_000:
                images = GridImages.empty(shape, has_intensity)
                row0, col0 = bounds[0], bounds[2]

    # Scratch buffers reused for every chunk (fresh memory costs a page fault per 4 kB on first touch).
    mask = np.empty(chunk, dtype=bool)
    valid_xyz = np.empty((3, chunk), dtype=np.float64)
    xyz_file = np.empty((3, chunk), dtype=np.float64)
    scratch_rgb = np.empty((chunk, 3), dtype=np.longlong) if has_color else None
    scratch_rc = np.empty((2, chunk), dtype=rc_type) if has_grid else None
    if images is not None:
        flat = np.empty(chunk, dtype=np.int64)
        rng32 = np.empty(chunk, dtype=np.float32)

    R = np.ascontiguousarray(T_file_scan[:3, :3])
    t = T_file_scan[:3, 3].copy()
    identity = np.array_equal(T_file_scan, np.eye(4))
    reader = points_node.reader(buffers)
    n_valid = n_read = 0
    try:
        while n_read < n:
            got = int(reader.read())
            if got == 0:
                break
            if state is not None:
                np.equal(state[:got], 0, out=mask[:got])
                m = int(np.count_nonzero(mask[:got]))
            else:
                m = got
            every = m == got
            sel = mask[:got]
            a, b = n_valid, n_valid + m
            if every:
                local = coords[:, :got]
            else:
                local = valid_xyz[:, :m]
                for k in range(3):
                    np.compress(sel, coords[k, :got], out=local[k])
            if spherical:
                local = _cartesian_rows_from_spherical(local)
            if identity:
                out[a:b] = local.T
            else:
                # float64 throughout: a UTM-sized t keeps sub-micrometre precision. The product goes into a
                # contiguous (3, m) scratch (into the strided view out[a:b].T it is ~20x slower), then one copy;
                # einsum, not matmul: BLAS spends more on threading a (3, 3) @ (3, m) product than on the product.
                xyz = xyz_file[:, :m]
                np.einsum("ij,jk->ik", R, local, out=xyz)
                for k in range(3):
                    xyz[k] += t[k]
                out[a:b] = xyz.T
            if has_intensity:
                if every:
                    intensity[a:b] = inten_raw[:got]
                else:
                    np.compress(sel, inten_raw[:got], out=intensity[a:b])
            if has_color:
                rgb = rgb_raw[:got] if every else np.compress(sel, rgb_raw[:got], axis=0, out=scratch_rgb[:m])
                color[a:b] = _color_uint8(rgb, color_full)
            if has_grid:
                if every:
                    rc = rc_raw[:, :got]
                else:
                    rc = scratch_rc[:, :m]
                    np.compress(sel, rc_raw[0, :got], out=rc[0])
                    np.compress(sel, rc_raw[1, :got], out=rc[1])
                row[a:b] = rc[0]
                col[a:b] = rc[1]
                if images is not None:
                    images = _scatter_chunk(images, rc, row0, col0, local, intensity[a:b] if has_intensity else None,
                                            a, flat[:m], rng32[:m], spherical)
            n_valid += m
            n_read += got
            if progress is not None:
                progress(done + n_read, total)
    finally:
        reader.close()
    if n_read != n:
        raise InputError(f"scan {index} ({name!r}) ended after {n_read} of {n} points", path=str(path),
                         fix="the file is truncated or corrupt: copy or export it again")

    piece = dict(name=str(name), intensity=None, color=None, row=None, col=None, grid=None,
                 T_file_scan=T_file_scan, fields=fields)
    if has_intensity:
        intensity.resize(n_valid, refcheck=False)
        if inten_limits is not None:  # the scanner's own scale (intensityLimits), as E57 intends
            lo, hi = inten_limits
            scale, offset = 1.0 / (hi - lo), -lo / (hi - lo)
        else:
            scale, offset = _intensity_affine(intensity, isinstance(proto["intensity"], libe57.IntegerNode))
        _apply_affine(intensity, scale, offset)
        if images is not None and images.intensity is not None:
            _apply_affine(images.intensity, scale, offset)
        piece["intensity"] = intensity
    if has_color:
        color.resize((n_valid, 3), refcheck=False)
        piece["color"] = color
    if has_grid:
        row.resize(n_valid, refcheck=False)
        col.resize(n_valid, refcheck=False)
        row_max = int(row.max()) if n_valid else -1
        col_max = int(col.max()) if n_valid else -1
        grid, row0, col0 = _e57_grid(node, row_max, col_max)
        if row0:
            row -= row0
        if col0:
            col -= col0
        piece.update(row=row, col=col, grid=grid)
        if images is None or images.index.shape != tuple(grid):
            images = GridImages.from_points(grid, row, col, _local_range(out[:n_valid], T_file_scan),
                                            piece["intensity"])
        piece["images"] = images
    return piece, n_valid


def _e57_index_bounds(scan_node):
    """``(row_min, row_max, col_min, col_max)`` from ``indexBounds``, or None when it is absent or incomplete."""
    if not scan_node.isDefined("indexBounds"):
        return None
    ib = scan_node["indexBounds"]
    vals = [_e57_child_number(ib, k) for k in ("rowMinimum", "rowMaximum", "columnMinimum", "columnMaximum")]
    if any(v is None for v in vals):
        return None
    r0, r1, c0, c1 = (int(v) for v in vals)
    if r1 < r0 or c1 < c0:
        return None
    return r0, r1, c0, c1


def _scatter_chunk(images, rc, row0: int, col0: int, local, inten, start: int, flat, rng32, spherical: bool):
    """Put one chunk's valid records into the grid images; returns the images, or None when an index lies outside
    the declared ``indexBounds`` (the caller then builds the images from the grid indices read)."""
    rows, cols = images.index.shape
    m = rc.shape[1]
    if m == 0:
        return images
    r, c = rc[0], rc[1]
    if int(r.min()) < row0 or int(r.max()) >= row0 + rows or int(c.min()) < col0 or int(c.max()) >= col0 + cols:
        return None
    np.subtract(r, row0, out=flat, casting="unsafe")
    flat *= cols
    flat += c
    flat -= col0
    images.index.reshape(-1)[flat] = np.arange(start, start + m, dtype=np.int32)
    sq = np.einsum("ij,ij->j", local, local)
    np.sqrt(sq, out=sq)
    rng32[...] = sq
    images.range_m.reshape(-1)[flat] = rng32
    if inten is not None and images.intensity is not None:
        images.intensity.reshape(-1)[flat] = inten
    return images


def _cartesian_rows_from_spherical(rae: np.ndarray) -> np.ndarray:
    """(3, N) E57 ``range, azimuth, elevation`` rows -> (3, N) ``x, y, z`` rows."""
    r, az, el = rae
    r_xy = r * np.cos(el)
    return np.stack([r_xy * np.cos(az), r_xy * np.sin(az), r * np.sin(el)])


def _local_range(points_file: np.ndarray, T_file_scan: np.ndarray) -> np.ndarray:
    """(N,) float32 range of file-frame points from the scanner at ``T_file_scan`` (a rotation keeps lengths)."""
    out = np.empty(len(points_file), dtype=np.float32)
    t = T_file_scan[:3, 3]
    for a in range(0, len(points_file), _E57_CHUNK):
        d = points_file[a:a + _E57_CHUNK] - t
        out[a:a + _E57_CHUNK] = np.sqrt(np.einsum("ij,ij->i", d, d))
    return out


def _cartesian_from_spherical(rae: np.ndarray) -> np.ndarray:
    """(N, 3) E57 ``range, azimuth, elevation`` -> (N, 3) ``x, y, z`` (azimuth from +x about +z, elevation from
    the xy plane)."""
    r, az, el = rae[:, 0], rae[:, 1], rae[:, 2]
    r_xy = r * np.cos(el)
    return np.column_stack([r_xy * np.cos(az), r_xy * np.sin(az), r * np.sin(el)])


# --- PLY and PCD (open3d) ----------------------------------------------------------------------------------------

_INTENSITY_NAMES = ("intensity", "scalar_intensity", "intensities", "reflectance", "remission", "i")


def _text_header(path: Path, end_markers: Sequence[str], max_bytes: int = 65536) -> list[str]:
    """Lines of an ASCII header (PLY, PCD) up to and including the first line starting with an end marker."""
    with open(path, "rb") as fh:
        head = fh.read(max_bytes)
    lines = []
    for raw in head.split(b"\n"):
        line = raw.decode("ascii", errors="replace").strip()
        lines.append(line)
        if any(line.upper().startswith(m) for m in end_markers):
            break
    return lines


def _read_open3d(path: Path, progress: Progress | None) -> Scan:
    import open3d as o3d

    ext = path.suffix.lower()
    header = _text_header(path, ["END_HEADER" if ext == ".ply" else "DATA"])
    if ext == ".ply":
        if not header or header[0] != "ply":
            raise InputError("not a PLY file (it does not start with 'ply')", path=str(path),
                             fix="re-export the scan as PLY")
        fields = [ln.split()[-1] for ln in header if ln.startswith("property")]
        grid_shape = None
        T_viewpoint = np.eye(4)
    else:
        keys = {ln.split()[0].upper(): ln.split()[1:] for ln in header if ln and not ln.startswith("#")}
        if "FIELDS" not in keys or "DATA" not in keys:
            raise InputError("not a PCD file (no FIELDS / DATA header lines)", path=str(path),
                             fix="re-export the scan as PCD")
        fields = keys["FIELDS"]
        try:
            width, height = int(keys.get("WIDTH", ["0"])[0]), int(keys.get("HEIGHT", ["1"])[0])
        except ValueError:
            width, height = 0, 1
        grid_shape = (height, width) if height > 1 and width > 0 else None
        T_viewpoint = _pcd_viewpoint(keys.get("VIEWPOINT"))
    limits.check_ply(path) if ext == ".ply" else limits.check_pcd(path)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        try:
            pcd = o3d.t.io.read_point_cloud(str(path))
        except RuntimeError as exc:
            raise InputError(f"open3d cannot read the file ({_first_line(exc)})", path=str(path),
                             fix="the file is truncated or corrupt: re-export it") from None
    attrs = set(pcd.point)
    if "positions" not in attrs:
        raise InputError("open3d read no points (truncated or corrupt file, or an empty cloud)", path=str(path),
                         fix="re-export the scan")
    points = pcd.point.positions.numpy()
    points = np.ascontiguousarray(points, dtype=np.float64)
    n_all = points.shape[0]
    intensity = color = row = col = None
    for name in attrs:
        if name.lower() in _INTENSITY_NAMES:
            intensity = pcd.point[name].numpy().reshape(-1)
            break
    if "colors" in attrs:
        color = pcd.point.colors.numpy()
    grid = None
    if grid_shape is not None and grid_shape[0] * grid_shape[1] == n_all:
        grid = grid_shape
        idx = np.arange(n_all)
        row, col = (idx // grid[1]).astype(np.int32), (idx % grid[1]).astype(np.int32)
    if ext == ".pcd":
        # PCL marks "no return" points of non-dense clouds with NaN coordinates: drop them, as E57 invalid states.
        finite = np.isfinite(points).all(axis=1)
        if not finite.all():
            nan_rows = np.isnan(points).all(axis=1)
            keep = finite | ~nan_rows  # a partly NaN or infinite point stays, and the check below reports it
            points = points[keep]
            intensity = intensity[keep] if intensity is not None else None
            color = color[keep] if color is not None else None
            row = row[keep] if row is not None else None
            col = col[keep] if col is not None else None
    if intensity is not None:
        intensity = normalise_intensity(intensity)
    if color is not None:
        color = _color_uint8(color)
    if progress is not None:
        progress(n_all, n_all)
    images = None
    if grid is not None:
        images = GridImages.from_points(grid, row, col, _local_range(points, T_viewpoint), intensity)
    part = ScanPart(name=path.stem, points=points, intensity=intensity, color=color, row=row, col=col, grid=grid,
                    T_file_scan=T_viewpoint, fields=fields, images=images)
    return _single_part_scan(path, part)


def _pcd_viewpoint(values) -> np.ndarray:
    """(4, 4) sensor pose of a PCD's ``VIEWPOINT tx ty tz qw qx qy qz`` (PCL's sensor origin and orientation: the
    points stay in the file frame, the sensor stands there); identity when absent or malformed."""
    T = np.eye(4)
    try:
        v = [float(x) for x in (values or [])]
    except ValueError:
        return T
    if len(v) != 7 or not np.all(np.isfinite(v)):
        return T
    from scipy.spatial.transform import Rotation

    q = np.array(v[3:])  # w, x, y, z
    if np.linalg.norm(q) < 1e-9:
        return T
    T[:3, :3] = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
    T[:3, 3] = v[:3]
    return T


# --- LAS / LAZ (laspy) -------------------------------------------------------------------------------------------

def _read_las(path: Path, progress: Progress | None) -> Scan:
    import laspy

    limits.check_las(path)
    try:
        las = laspy.read(str(path))
    except laspy.errors.LaspyException as exc:
        msg = _first_line(exc)
        fix = "the file is truncated or corrupt: re-export it"
        if "LazBackend" in msg or "laz" in msg.lower():
            fix = "install a LAZ backend (pip install 'laspy[lazrs]') or convert the file to .las"
        raise InputError(f"laspy cannot read the file ({msg})", path=str(path), fix=fix) from None
    except (OSError, ValueError, EOFError, IndexError) as exc:
        raise InputError(f"laspy cannot read the file ({_first_line(exc)})", path=str(path),
                         fix="the file is truncated or corrupt: re-export it") from None
    n = len(las.points)
    points = np.empty((n, 3), dtype=np.float64)
    points[:, 0] = las.x  # scaled: X * scale + offset, in float64
    points[:, 1] = las.y
    points[:, 2] = las.z
    dims = list(las.point_format.dimension_names)
    intensity = normalise_intensity(np.asarray(las.intensity)) if "intensity" in dims and n else None
    color = None
    if {"red", "green", "blue"} <= set(dims) and n:
        color = _color_uint8(np.column_stack([las.red, las.green, las.blue]))
    if progress is not None:
        progress(n, n)
    part = ScanPart(name=path.stem, points=points, intensity=intensity, color=color, row=None, col=None, grid=None,
                    T_file_scan=np.eye(4), fields=dims)
    return _single_part_scan(path, part)


# --- ASCII -------------------------------------------------------------------------------------------------------

_COMMENTS = ("#", "//")


def _split(line: str, sep: str | None) -> list[str]:
    return [tok.strip().strip('"').strip("'") for tok in (line.split(sep) if sep else line.split())]


def _is_number(tok: str) -> bool:
    try:
        float(tok)
    except ValueError:
        return False
    return True


def ascii_separator(line: str) -> str | None:
    """The separator of an ASCII point line: ``;``, ``,`` or tab if present, else ``None`` (runs of whitespace)."""
    for sep in (";", ",", "\t"):
        if sep in line:
            return sep
    return None


def _read_ascii(path: Path, progress: Progress | None) -> Scan:
    with open(path, "rb") as fh:
        head = fh.read(65536)
    if b"\x00" in head:
        raise InputError("not a text file (it holds binary data)", path=str(path),
                         fix="give an ASCII point file 'x y z [intensity]', or a .e57/.ply/.pcd/.las file")
    text = head.decode("utf-8", errors="replace")
    lines = text.splitlines()
    if len(head) == 65536 and lines:
        lines = lines[:-1]  # the last line may be cut by the read
    header_names = header_line = first = None
    for lineno, line in enumerate(lines, start=1):
        stripped = line.strip()
        if not stripped:
            continue
        if stripped.startswith(_COMMENTS):
            # A comment, or CloudCompare's "//X,Y,Z,..." header.
            content = stripped.lstrip("/#").strip()
            tokens = _split(content, ascii_separator(content))
            if header_names is None and len(tokens) >= 3 and not any(_is_number(t) for t in tokens):
                header_names, header_line = [t.lower().replace(" ", "_") for t in tokens], lineno
            continue
        sep = ascii_separator(stripped)
        tokens = _split(stripped, sep)
        if all(_is_number(t) for t in tokens):
            first = (lineno, sep, tokens)
            break
        if header_names is None and not any(_is_number(t) for t in tokens):
            header_names, header_line = [t.lower().replace(" ", "_") for t in tokens], lineno
            continue
        raise InputError(f"line {lineno}: {stripped[:60]!r} is neither a header nor a point 'x y z [intensity]'",
                         path=str(path), fix="give one point a line: numbers separated by space, tab, comma or "
                                             "semicolon, after at most one header line")
    if first is None:
        raise InputError("no point line found (expected 'x y z [intensity]' numbers)", path=str(path),
                         fix="give one point a line: x y z [intensity], separated by space, tab, comma or semicolon")
    skip = first[0] - 1
    lineno, sep, tokens = first
    ncols = len(tokens)
    if ncols < 3:
        raise InputError(f"line {lineno}: {ncols} column(s) but a point needs at least x y z", path=str(path),
                         fix="give one point a line: x y z [intensity]")
    if header_names is not None and len(header_names) != ncols:
        raise InputError(f"line {header_line}: header has {len(header_names)} columns but line {lineno} has {ncols}",
                         path=str(path), fix="make the header name every column, or remove it")
    try:
        data = np.loadtxt(path, dtype=np.float64, delimiter=sep, comments=_COMMENTS, skiprows=skip, ndmin=2,
                          encoding="utf-8")
    except ValueError as exc:
        where = _first_bad_ascii_line(path, skip, sep, ncols) or _first_line(exc)
        raise InputError(f"cannot parse the points: {where}", path=str(path),
                         fix=f"every line must hold the same {ncols} numbers as line {lineno}") from None
    if data.shape[1] < 3:
        raise InputError(f"{data.shape[1]} column(s) but a point needs at least x y z", path=str(path),
                         fix="give one point a line: x y z [intensity]")
    cols = _ascii_columns(header_names, data, path)
    points = np.ascontiguousarray(data[:, cols["xyz"]])
    intensity = normalise_intensity(data[:, cols["intensity"]]) if cols.get("intensity") is not None else None
    color = _color_uint8(data[:, cols["rgb"]]) if cols.get("rgb") is not None else None
    fields = header_names or (["x", "y", "z"] + (["intensity"] if intensity is not None else [])
                              + (["red", "green", "blue"] if color is not None else []))
    if progress is not None:
        progress(points.shape[0], points.shape[0])
    part = ScanPart(name=path.stem, points=points, intensity=intensity, color=color, row=None, col=None, grid=None,
                    T_file_scan=np.eye(4), fields=list(fields))
    return _single_part_scan(path, part)


def _first_bad_ascii_line(path: Path, skip: int, sep: str | None, ncols: int) -> str | None:
    """``"line N: ..."`` for the first line after ``skip`` that is not ``ncols`` numbers (the slow path, on error)."""
    with open(path, encoding="utf-8", errors="replace") as fh:
        for lineno, line in enumerate(fh, start=1):
            stripped = line.strip()
            if lineno <= skip or not stripped or stripped.startswith(_COMMENTS):
                continue
            tokens = _split(stripped, sep)
            if len(tokens) != ncols:
                return f"line {lineno} has {len(tokens)} column(s), not {ncols}"
            bad = [t for t in tokens if not _is_number(t)]
            if bad:
                return f"line {lineno}: {bad[0]!r} is not a number"
    return None


def _ascii_columns(names: list[str] | None, data: np.ndarray, path: Path) -> dict:
    ncols = data.shape[1]
    if names is None:
        out = {"xyz": [0, 1, 2], "intensity": None, "rgb": None}
        extra = data[:, 3:6] if ncols >= 6 else None
        if ncols in (6, 7) and extra is not None and np.all(extra >= 0) and np.all(extra <= 255) \
                and np.all(np.mod(extra, 1) == 0):
            # CloudCompare's "x y z r g b [scalar]" export: three integer columns 0..255 after the coordinates.
            out["rgb"] = [3, 4, 5]
            out["intensity"] = 6 if ncols == 7 else None
        elif ncols >= 4:
            out["intensity"] = 3
        return out
    index = {n: i for i, n in enumerate(names)}

    def find(*candidates):
        for c in candidates:
            if c in index:
                return index[c]
        return None

    xyz = [find("x", "coord_x", "//x", "easting", "e"), find("y", "coord_y", "northing", "n"),
           find("z", "coord_z", "height", "h", "elevation")]
    if any(c is None for c in xyz):
        if names[:3] and all(not n or n in ("x", "y", "z") for n in names[:3]):
            xyz = [0, 1, 2]
        else:
            raise InputError(f"the header {names} names no x, y, z columns", path=str(path),
                             fix="name the columns x,y,z[,intensity] or remove the header line")
    inten = find(*_INTENSITY_NAMES, "scalar_field", "sf", "scalar")
    rgb = [find("r", "red"), find("g", "green"), find("b", "blue")]
    return {"xyz": xyz, "intensity": inten, "rgb": rgb if all(c is not None for c in rgb) else None}
