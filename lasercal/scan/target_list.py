"""Read a list of scan targets: the ``id,x,y,z,sx,sy,sz`` CSV of ``lasercal scan-targets``, or picked points.

Two forms, told apart by the first line that is not blank or a ``#`` comment:

- a header naming ``sx``, ``sy`` or ``sz``: the target list written by ``lasercal scan-targets`` (FORMATS.md), read
  strictly: header ``id,x,y,z,sx,sy,sz`` (any order, extra columns ignored), one target a line, scan frame, metres;
  ``s*`` are positive standard deviations;
- anything else: picked points (:func:`lasercal.scan.picks.read_picks`: a CloudCompare "point list picking"
  export, ``x,y,z`` / ``index,x,y,z`` / ``label,x,y,z``, or a CSV ``id,x,y,z``), every coordinate with the
  standard deviation ``pick_sigma_m`` the caller gives (a point clicked on the cloud has no fitted covariance).

Coordinates are float64 as written (UTM scale loses nothing). Errors name the file, the line and the fix.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError

REQUIRED_COLUMNS = ("id", "x", "y", "z", "sx", "sy", "sz")
SIGMA_COLUMNS = ("sx", "sy", "sz")
CSV_FIX = "write a header line id,x,y,z,sx,sy,sz and one target a line (metres), as 'lasercal scan-targets' does"
MIN_TARGETS = 3
"""A registration needs at least three targets (the fiducials)."""


@dataclass(frozen=True)
class TargetList:
    """Scan targets read from a file.

    ids : target ids, in file order; xyz_scan_m : (N, 3) float64 positions in the scan frame, m;
    sigma_scan_m : (N, 3) float64 standard deviations of x, y, z, m; source : "scan-targets" (the CSV with
    sigmas) or "picked" (a point list, every sigma the caller's ``pick_sigma_m``)
    """

    ids: list[str]
    xyz_scan_m: np.ndarray
    sigma_scan_m: np.ndarray
    source: str

    @property
    def cov_scan(self) -> np.ndarray:
        """(N, 3, 3) diagonal covariances, m^2."""
        cov = np.zeros((len(self.ids), 3, 3))
        cov[:, [0, 1, 2], [0, 1, 2]] = self.sigma_scan_m ** 2
        return cov


def read_target_list(path, pick_sigma_m: float) -> TargetList:
    """Read a scan-targets CSV or a picked-point list (see the module docstring).

    pick_sigma_m : standard deviation given to every coordinate of a picked point, m (positive)
    Raises :class:`InputError` naming the file, the line and the fix: a missing file, a missing column, a value that
    is not a positive / finite number, a duplicate id, fewer than 3 targets.
    """
    path = Path(path)
    text = _read_text(path)
    first = next((ln.strip() for ln in text.splitlines() if ln.strip() and not ln.strip().startswith("#")), "")
    names = [t.strip().strip('"').lower() for t in first.split(",")]
    if not first or any(c in names for c in SIGMA_COLUMNS):     # an empty file: the CSV reader says so
        ids, xyz, sigma = _read_csv(text, path)
        source = "scan-targets"
    else:
        from .picks import read_picks

        if not pick_sigma_m > 0:
            raise InputError(f"pick sigma {pick_sigma_m} must be positive", path=str(path),
                             fix="give the standard deviation of a picked point in metres, e.g. 0.003")
        picks = read_picks(path)
        ids = [pid for pid, _ in picks]
        xyz = np.array([p for _, p in picks], dtype=np.float64).reshape(-1, 3)
        sigma = np.full_like(xyz, float(pick_sigma_m))
        source = "picked"
    if len(ids) < MIN_TARGETS:
        raise InputError(f"has {len(ids)} target(s); at least 3 (the fiducials) are needed", path=str(path),
                         fix="check that 'lasercal scan-targets' found the fiducial spheres (--kind, --diameter) "
                             "and that they are visible from the scanner")
    return TargetList(ids, xyz, sigma, source)


def _read_text(path: Path) -> str:
    try:
        return path.read_bytes().decode("utf-8-sig")
    except FileNotFoundError:
        raise InputError("file not found", path=str(path),
                         fix="give the CSV written by 'lasercal scan-targets'") from None
    except IsADirectoryError:
        raise InputError("is a folder, expected a CSV file", path=str(path), fix="give the file inside it") from None
    except UnicodeDecodeError:
        raise InputError("not a UTF-8 text file", path=str(path), fix=CSV_FIX) from None


def _read_csv(text: str, path: Path) -> tuple[list[str], np.ndarray, np.ndarray]:
    """The strict ``id,x,y,z,sx,sy,sz`` reader: (ids, xyz (N, 3), sigma (N, 3))."""
    columns = None
    width = 0
    ids, xyz, sigma, line_of = [], [], [], {}
    for lineno, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        tokens = [t.strip().strip('"') for t in stripped.split(",")]
        if columns is None:
            names = [t.lower() for t in tokens]
            missing = [c for c in REQUIRED_COLUMNS if c not in names]
            if missing:
                raise InputError(f"line {lineno}: header {stripped[:80]!r} lacks column(s) {', '.join(missing)}",
                                 path=str(path), fix=CSV_FIX)
            columns = {c: names.index(c) for c in REQUIRED_COLUMNS}
            width = len(names)
            continue
        if len(tokens) != width:
            raise InputError(f"line {lineno}: {len(tokens)} value(s) but the header has {width} columns",
                             path=str(path), fix=CSV_FIX)
        values = {}
        for c in REQUIRED_COLUMNS[1:]:
            tok = tokens[columns[c]]
            try:
                v = float(tok)
            except ValueError:
                raise InputError(f"line {lineno}: column '{c}' is {tok!r}, not a number", path=str(path),
                                 fix=CSV_FIX) from None
            if not np.isfinite(v):
                raise InputError(f"line {lineno}: column '{c}' is {tok!r}, not a finite number", path=str(path),
                                 fix=CSV_FIX)
            if c in SIGMA_COLUMNS and v <= 0:
                raise InputError(f"line {lineno}: standard deviation '{c}' is {v}, must be positive", path=str(path),
                                 fix="give each target's standard deviations in metres (e.g. 0.0007)")
            values[c] = v
        tid = tokens[columns["id"]]
        if not tid:
            raise InputError(f"line {lineno}: empty id", path=str(path), fix="give every target an id")
        if tid in line_of:
            raise InputError(f"line {lineno}: id {tid!r} already used on line {line_of[tid]}", path=str(path),
                             fix="give every target its own id")
        line_of[tid] = lineno
        ids.append(tid)
        xyz.append([values["x"], values["y"], values["z"]])
        sigma.append([values["sx"], values["sy"], values["sz"]])
    if columns is None:
        raise InputError("no header line id,x,y,z,sx,sy,sz (the file is empty)", path=str(path), fix=CSV_FIX)
    return ids, np.array(xyz, dtype=np.float64).reshape(-1, 3), np.array(sigma, dtype=np.float64).reshape(-1, 3)
