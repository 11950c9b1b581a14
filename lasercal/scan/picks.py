"""Read picked points: CloudCompare "point list picking" exports and ``id,x,y,z`` CSV files.

CloudCompare writes one point a line, no header, ``%.12f`` (older versions ``%f``), in one of three forms:
``x,y,z``; ``index,x,y,z``; ``label,x,y,z`` (default label ``Point #N``). Files edited by hand or re-saved by
CloudCompare's ASCII tools may use spaces, tabs or semicolons instead of commas. A CSV with a header line naming
the columns (``id,x,y,z``, also lasercal's own ``id,x,y,z,sx,sy,sz`` target files) is read by column name.

Ids are the label, else the index, else ``P1 .. Pn`` in file order. Coordinates are float64 in the scan frame.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError, excerpt

_FIX = "write one point a line: 'x,y,z', 'index,x,y,z' or 'label,x,y,z' (CloudCompare), or a CSV with header id,x,y,z"


def _separator(line: str) -> str | None:
    for sep in (",", ";", "\t"):
        if sep in line:
            return sep
    return None  # runs of whitespace


def _tokens(line: str, sep: str | None) -> list[str]:
    return [t.strip().strip('"').strip("'").strip() for t in (line.split(sep) if sep else line.split())]


def _float(tok: str) -> float | None:
    try:
        value = float(tok)
    except ValueError:
        return None
    return value


def read_picks(path) -> list[tuple[str, np.ndarray]]:
    """Read a picked-points file.

    Parameters
    ----------
    path : str or Path
        CloudCompare point-list export (``.txt``, ``.csv``, ``.asc``) or a CSV with header ``id,x,y,z``.

    Returns
    -------
    list of (id, xyz)
        ``id`` : str, the label, the index, or ``P<k>`` (k from 1) when the file has none.
        ``xyz`` : (3,) float64, in the scan frame.

    Raises
    ------
    InputError
        Missing or empty file, a line that is not a point (file and line named), duplicate ids.
    """
    path = Path(path)
    from ..model.files import read_bytes

    if not path.exists():
        raise InputError("no such file", path=str(path), fix="check the targets 'file' path (relative to session.yaml)")
    raw = read_bytes(path, "picked points")
    if b"\x00" in raw[:65536]:
        raise InputError("not a text file (it holds binary data)", path=str(path), fix=_FIX)
    text = raw.decode("utf-8-sig", errors="replace")

    columns = None  # header mapping {"id": i or None, "x": i, "y": i, "z": i}
    picks: list[tuple[str, np.ndarray]] = []
    lines_of: dict[str, int] = {}
    for lineno, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped or stripped.startswith("//"):
            continue
        sep = _separator(stripped)
        toks = _tokens(stripped, sep)
        if columns is None and not picks and _float(toks[-1]) is None:
            columns = _header_columns(toks, path, lineno)
            continue
        if stripped.startswith("#") and _float(toks[-1]) is None:
            continue  # a comment
        if columns is not None:
            needed = max(v for v in columns.values() if v is not None)
            if len(toks) <= needed:
                raise InputError(f"line {lineno}: {len(toks)} column(s) but the header names {needed + 1}",
                                 path=str(path), fix=_FIX)
            xyz_tok = [toks[columns[k]] for k in "xyz"]
            ident = toks[columns["id"]] if columns["id"] is not None else None
        else:
            if len(toks) < 3:
                raise InputError(f"line {lineno} has {len(toks)} value(s), a point needs x y z",
                                 path=str(path), fix=_FIX)
            xyz_tok = toks[-3:]
            lead = toks[:-3]
            # With whitespace separators a label such as "Point #3" splits in two: join it back.
            ident = " ".join(lead) if lead else None
        xyz = [_float(t) for t in xyz_tok]
        if any(v is None for v in xyz):
            raise InputError(f"line {lineno}: coordinates {xyz_tok} are not numbers", path=str(path), fix=_FIX)
        xyz = np.array(xyz, dtype=np.float64)
        if not np.isfinite(xyz).all():
            raise InputError(f"line {lineno}: coordinates {xyz.tolist()} are not finite", path=str(path), fix=_FIX)
        if ident is not None:
            as_number = _float(ident)
            if as_number is not None and as_number == int(as_number):
                ident = str(int(as_number))  # CloudCompare index: "3", not "3.000000"
        if not ident:
            ident = f"P{len(picks) + 1}"
        if ident in lines_of:
            raise InputError(f"line {lineno}: id {excerpt(ident, 30)} already used on line {lines_of[ident]}",
                             path=str(path),
                             fix="give every picked point its own label")
        lines_of[ident] = lineno
        picks.append((ident, xyz))
    if not picks:
        raise InputError("no picked point in the file", path=str(path), fix=_FIX)
    return picks


def _header_columns(tokens: list[str], path: Path, lineno: int) -> dict:
    names = [t.lower().lstrip("/").strip() for t in tokens]
    index = {n: i for i, n in enumerate(names)}

    def find(*candidates):
        for c in candidates:
            if c in index:
                return index[c]
        return None

    cols = {"id": find("id", "label", "name", "index", "point"), "x": find("x"), "y": find("y"), "z": find("z")}
    if cols["x"] is None or cols["y"] is None or cols["z"] is None:
        raise InputError(f"line {lineno} ({len(tokens)} field(s)) is not a point and not a header with x, y, z columns",
                         path=str(path), fix=_FIX)
    return cols
