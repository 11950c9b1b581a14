"""Picked points: image picks (FORMATS.md "Picked image points"), scan picks as CloudCompare writes them, and the
picking workbench's autosave journal. Strict readers, atomic writers.

Image picks ``picks/c001_thermal.csv``::

    id,u,v,su,sv
    S03,412.25,190.50,0.8,0.8
    P7,101.00,33.75,,

Header ``id,u,v`` or ``id,u,v,su,sv``; pixels in the OpenCV convention (u right, v down, the centre of the top-left
pixel is (0, 0)); ``su``, ``sv`` are standard deviations in px, and an empty ``su``/``sv`` cell (or no such columns)
means the session's default picking sigma (:data:`DEFAULT_PICK_SIGMA_PX`, or ``pick_sigma_px`` in session.yaml).
``id`` names a scan target (a picked point's label or a detected target's id). Lines starting with ``#`` and blank
lines are ignored. Every error names the file and the line.

Scan picks are written in CloudCompare's "point list picking" form ``label,x,y,z`` with ``%.12f`` (CONVENTIONS.md);
:func:`lasercal.scan.picks.read_picks` reads them back.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError, ValidationError
from .yamlio import write_bytes_atomic

DEFAULT_PICK_SIGMA_PX = 1.0
"""Standard deviation of a point clicked by hand on a zoomed image (a target centre, a corner): about one pixel.
Careful picks reach 0.5 px; the default is the conservative end so a calibration from picks is not optimistic
(the calibration's variance factor scales covariances up when residuals show more, never down)."""

IMAGE_PICKS_HEADER = ("id", "u", "v")
IMAGE_PICKS_HEADER_SIGMA = ("id", "u", "v", "su", "sv")
_IMAGE_FIX = "write a header line 'id,u,v' (or 'id,u,v,su,sv') and one point a line, e.g. 'S03,412.25,190.5'"
_ID_RE = re.compile(r"^[^,;\s\"'#][^,;\"']*$")
"""An id is written unquoted in a comma-separated file: no commas, semicolons or quotes, not starting with '#'."""

JOURNAL_SCHEMA_VERSION = 1


@dataclass(frozen=True)
class ImagePick:
    """One picked image point. ``uv`` : (2,) px, OpenCV convention; ``sigma_px`` : (2,) standard deviations of u and
    v in px, or None (the session's default applies); ``line`` : line number in its file (0 when not from a file)."""

    id: str
    uv: tuple[float, float]
    sigma_px: tuple[float, float] | None = None
    line: int = 0

    def cov(self, default_sigma_px: float) -> np.ndarray:
        """(2, 2) covariance in px^2 (diagonal: a click has no preferred direction)."""
        su, sv = self.sigma_px if self.sigma_px is not None else (default_sigma_px, default_sigma_px)
        return np.diag([su * su, sv * sv])


@dataclass(frozen=True)
class ImagePicks:
    """The picks of one camera in one capture, in file order. ``path`` is the file read (None when built)."""

    picks: tuple[ImagePick, ...]
    path: Path | None = None

    @property
    def ids(self) -> list[str]:
        return [p.id for p in self.picks]

    def by_id(self) -> dict[str, ImagePick]:
        return {p.id: p for p in self.picks}


def valid_pick_id(value: str) -> bool:
    """True when ``value`` can be written as a pick id in the CSV and CloudCompare forms."""
    return isinstance(value, str) and bool(_ID_RE.match(value)) and value == value.strip() and len(value) <= 64


def _error(path, lineno: int | None, message: str, fix: str = _IMAGE_FIX) -> InputError:
    where = f"line {lineno}: " if lineno else ""
    return InputError(f"{where}{message}", path=str(path), fix=fix)


def _number(tok: str, path, lineno: int, name: str) -> float:
    try:
        value = float(tok)
    except ValueError:
        raise _error(path, lineno, f"{name} = {tok!r} is not a number") from None
    if not math.isfinite(value):
        raise _error(path, lineno, f"{name} = {tok!r} is not finite")
    return value


def image_picks_from_text(text: str, path) -> ImagePicks:
    """Parse the text of an image picks CSV (see the module docstring); ``path`` names it in errors."""
    header = None
    picks: list[ImagePick] = []
    first_line: dict[str, int] = {}
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        toks = [t.strip() for t in line.split(",")]
        if header is None:
            names = tuple(t.lower() for t in toks)
            if names not in (IMAGE_PICKS_HEADER, IMAGE_PICKS_HEADER_SIGMA):
                raise _error(path, lineno, f"the header is {line[:60]!r}, expected 'id,u,v' or 'id,u,v,su,sv'")
            header = names
            continue
        if len(toks) != len(header):
            raise _error(path, lineno, f"{len(toks)} value(s) but the header names {len(header)} "
                         f"({','.join(header)})")
        pid = toks[0]
        if not pid:
            raise _error(path, lineno, "the id is empty", fix="give every point the id of its scan target")
        u = _number(toks[1], path, lineno, "u")
        v = _number(toks[2], path, lineno, "v")
        sigma = None
        if len(header) == 5:
            su_tok, sv_tok = toks[3], toks[4]
            if bool(su_tok) != bool(sv_tok):
                raise _error(path, lineno, "gives one of su, sv but not the other",
                             fix="give both standard deviations, or leave both cells empty for the default")
            if su_tok:
                su = _number(su_tok, path, lineno, "su")
                sv = _number(sv_tok, path, lineno, "sv")
                if su <= 0 or sv <= 0:
                    raise _error(path, lineno, f"su, sv = {su:g}, {sv:g} px must be positive",
                                 fix="give standard deviations in px, e.g. 0.8")
                sigma = (su, sv)
        if pid in first_line:
            raise _error(path, lineno, f"duplicate id {pid!r} (also on line {first_line[pid]})",
                         fix="pick each target once per image; delete one of the two lines")
        first_line[pid] = lineno
        picks.append(ImagePick(pid, (u, v), sigma, lineno))
    if header is None:
        raise _error(path, None, "the file is empty (no header line)")
    return ImagePicks(tuple(picks), Path(path))


def read_image_picks(path) -> ImagePicks:
    """Read an image picks CSV strictly (InputError naming the file and line for anything wrong)."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise InputError("picks file not found", path=str(path),
                         fix="the path in the capture's 'picks' is relative to session.yaml") from None
    except IsADirectoryError:
        raise InputError("is a folder, expected a picks CSV", path=str(path), fix="name the CSV file") from None
    except OSError as e:
        raise InputError(f"cannot read: {e.strerror}", path=str(path), fix="check permissions") from None
    if b"\x00" in raw[:65536]:
        raise InputError("not a text file (it holds binary data)", path=str(path), fix=_IMAGE_FIX)
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise InputError(f"not UTF-8 text (byte {e.start})", path=str(path), fix="save the file as UTF-8") from None
    return image_picks_from_text(text, path)


def _fmt(x: float) -> str:
    return f"{x:.4f}"


def image_picks_text(picks) -> str:
    """The CSV text of ``picks`` (ImagePick items): ``id,u,v,su,sv`` with empty sigma cells where none is given."""
    lines = [",".join(IMAGE_PICKS_HEADER_SIGMA)]
    seen = set()
    for p in picks:
        if not valid_pick_id(p.id):
            raise ValueError(f"pick id {p.id!r} cannot be written (no commas, quotes or leading '#')")
        if p.id in seen:
            raise ValueError(f"duplicate pick id {p.id!r}")
        seen.add(p.id)
        u, v = (float(x) for x in p.uv)
        if not (math.isfinite(u) and math.isfinite(v)):
            raise ValueError(f"pick {p.id!r} has non-finite pixels {p.uv}")
        s = ("", "") if p.sigma_px is None else tuple(f"{float(x):.4g}" for x in p.sigma_px)
        lines.append(f"{p.id},{_fmt(u)},{_fmt(v)},{s[0]},{s[1]}")
    return "\n".join(lines) + "\n"


def write_image_picks(path, picks) -> Path:
    """Write image picks atomically (temp file + rename; the previous file stays intact on failure)."""
    return write_bytes_atomic(path, image_picks_text(picks).encode("utf-8"))


def scan_picks_text(picks) -> str:
    """CloudCompare "point list picking" text ``label,x,y,z`` (``%.12f``) of ``picks``: (id, xyz (3,)) pairs in the
    scan frame, metres (float64: georeferenced coordinates keep their millimetres)."""
    lines = []
    seen = set()
    for pid, xyz in picks:
        if not valid_pick_id(pid):
            raise ValueError(f"pick id {pid!r} cannot be written (no commas, quotes or leading '#')")
        if pid in seen:
            raise ValueError(f"duplicate pick id {pid!r}")
        seen.add(pid)
        x, y, z = (float(c) for c in np.asarray(xyz, dtype=np.float64).reshape(3))
        if not all(math.isfinite(c) for c in (x, y, z)):
            raise ValueError(f"pick {pid!r} has non-finite coordinates")
        lines.append(f"{pid},{x:.12f},{y:.12f},{z:.12f}")
    return "\n".join(lines) + ("\n" if lines else "")


def write_scan_picks(path, picks) -> Path:
    """Write scan picks atomically as a CloudCompare point list (see :func:`scan_picks_text`)."""
    return write_bytes_atomic(path, scan_picks_text(picks).encode("utf-8"))


# --- the workbench's journal ---------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ScanPick:
    """A point picked in the scan: ``xyz`` (3,) scan (file) frame, metres; ``sigma_m`` its standard deviation when
    it snapped to a detected target (else None: the session's picking sigma); ``source`` "click" | "snap"."""

    id: str
    xyz: tuple[float, float, float]
    sigma_m: float | None = None
    source: str = "click"


@dataclass(frozen=True)
class PickJournal:
    """Every pick of a workbench, written after each change so none is lost on a reload or a crash.

    scan : tuple of ScanPick; images : {(capture id, camera): tuple of ImagePick}; saved : whether the session's
    picks files hold exactly this (False: unsaved changes).
    """

    scan: tuple[ScanPick, ...] = ()
    images: dict = field(default_factory=dict)
    saved: bool = True

    def to_dict(self) -> dict:
        return {"schema_version": JOURNAL_SCHEMA_VERSION, "saved": bool(self.saved),
                "scan": [{"id": p.id, "xyz": [float(c) for c in p.xyz], "sigma_m": p.sigma_m, "source": p.source}
                         for p in self.scan],
                "images": [{"capture": c, "camera": cam,
                            "picks": [{"id": p.id, "uv": [float(x) for x in p.uv],
                                       "sigma_px": None if p.sigma_px is None else [float(x) for x in p.sigma_px]}
                                      for p in picks]}
                           for (c, cam), picks in sorted(self.images.items())]}


def _journal_error(path, message: str) -> ValidationError:
    return ValidationError(message, path=str(path), fix="delete the journal to start from the saved picks files")


def journal_from_dict(data, path) -> PickJournal:
    """Strict reader of :meth:`PickJournal.to_dict` (ValidationError naming the file)."""
    try:
        if data.get("schema_version") != JOURNAL_SCHEMA_VERSION:
            raise _journal_error(path, f"schema_version {data.get('schema_version')!r} is not "
                                       f"{JOURNAL_SCHEMA_VERSION}")
        scan = []
        for p in data["scan"]:
            xyz = tuple(float(c) for c in p["xyz"])
            sig = p.get("sigma_m")
            if len(xyz) != 3 or not all(math.isfinite(c) for c in xyz) or not valid_pick_id(p["id"]):
                raise _journal_error(path, f"scan pick {p!r} is malformed")
            scan.append(ScanPick(p["id"], xyz, None if sig is None else float(sig), str(p.get("source", "click"))))
        images = {}
        for entry in data["images"]:
            picks = []
            for p in entry["picks"]:
                uv = tuple(float(x) for x in p["uv"])
                sig = p.get("sigma_px")
                if len(uv) != 2 or not all(math.isfinite(x) for x in uv) or not valid_pick_id(p["id"]):
                    raise _journal_error(path, f"image pick {p!r} is malformed")
                picks.append(ImagePick(p["id"], uv, None if sig is None else tuple(float(x) for x in sig)))
            images[(str(entry["capture"]), str(entry["camera"]))] = tuple(picks)
        return PickJournal(tuple(scan), images, bool(data.get("saved", False)))
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise _journal_error(path, f"malformed journal ({exc})") from None


def read_journal(path) -> PickJournal:
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise _journal_error(path, f"cannot read the journal ({exc})") from None
    if not isinstance(data, dict):
        raise _journal_error(path, "the journal is not a JSON object")
    return journal_from_dict(data, path)


def write_journal(path, journal: PickJournal) -> Path:
    return write_bytes_atomic(path, (json.dumps(journal.to_dict(), indent=1) + "\n").encode("utf-8"))
