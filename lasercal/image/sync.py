"""Pair the frames of two camera streams by time stamp (nearest adjacent time), skipping thermal NUC gaps.

The rule is the "nearest adjacent time" of Han, Gu & Gu, *An Accurate Calibration Method of a Multi Camera
System* (section 4, eq. 11): for each frame of the **slower** stream, take the nearest frame of the other stream;
keep the pair only if ``|dt| <= threshold``, the threshold being half the frame interval of the slower stream.
A thermal camera stops for 1.5-2 s at each non-uniformity correction (NUC); a gap longer than ``nuc_gap_s`` in
either stream is a NUC gap, and no pair may span one: a frame next to a gap is paired only with frames on its own
side of the gap, never with a frame of the other stream that lies inside the gap (skipped, never mispaired).
Each frame is used at most once; conflicts go to the smallest ``|dt|``.

Conventions: stamps are float64 seconds on one clock shared by both streams (any origin: epoch or session start);
``dt_s = stamp_b - stamp_a``. Frame intervals are estimated as the median of each stream's stamp differences,
which NUC gaps and dropped frames do not bias.

Two layers live here:
- :func:`sync_streams`: pure, arrays in, :class:`SyncResult` out (no files, no printing);
- :func:`read_stamps`: a stream's stamps from a ``frame,stamp`` CSV or from a folder of images whose names carry
  the stamp (see its docstring for the name and unit rules).
"""

from __future__ import annotations

import datetime as _dt
import re
from dataclasses import dataclass, field
from decimal import Decimal, InvalidOperation
from pathlib import Path
from typing import NamedTuple, Sequence

import numpy as np

from ..errors import InputError, excerpt

# Why a frame was not paired (keys of SyncResult.summary()["dropped"][stream]["by_reason"]).
DROP_REASONS = {
    "outside_overlap": "before the other stream starts or after it ends",
    "inside_nuc_gap": "inside a NUC gap of the other stream",
    "across_nuc_gap": "its only partners within the threshold lie across a NUC gap",
    "beyond_threshold": "no frame of the other stream within the threshold",
    "not_nearest": "its partners within the threshold were paired with nearer frames",
}


class SyncPair(NamedTuple):
    """One kept pair: frame labels, stamps (s) and ``dt_s = stamp_b - stamp_a``."""

    frame_a: object
    frame_b: object
    stamp_a: float
    stamp_b: float
    dt_s: float


class DroppedFrame(NamedTuple):
    """A frame left unpaired and why (a key of :data:`DROP_REASONS`)."""

    frame: object
    stamp: float
    reason: str


class NucGap(NamedTuple):
    """A stamp gap longer than ``nuc_gap_s`` in ``stream``: last frame before at ``start_s``, first after at
    ``end_s`` (so the duration includes up to one frame interval beyond the camera's pause)."""

    start_s: float
    end_s: float
    stream: str

    @property
    def duration_s(self) -> float:
        return self.end_s - self.start_s


@dataclass(frozen=True)
class SyncOptions:
    """nuc_gap_s : a stamp gap longer than this (s) is a NUC; threshold_s : max |dt| of a kept pair (None: half the
    slower stream's frame interval); interval_a_s, interval_b_s : frame intervals (None: median stamp difference)."""

    nuc_gap_s: float = 1.5
    threshold_s: float | None = None
    interval_a_s: float | None = None
    interval_b_s: float | None = None


@dataclass(frozen=True)
class SyncResult:
    """Pairs of two streams and the diagnostics of the pairing.

    pairs : list of SyncPair (frame_a, frame_b, stamp_a, stamp_b, dt_s), in time order
    index_pairs : (K, 2) int, the frame indices (into the input arrays) of each pair
    dropped_a, dropped_b : list of DroppedFrame (frame, stamp, reason)
    nuc_gaps : list of NucGap (start_s, end_s, stream), in time order
    interval_a_s, interval_b_s : frame intervals used (s); threshold_s : max |dt| of a kept pair (s)
    """

    pairs: list
    index_pairs: np.ndarray
    dropped_a: list
    dropped_b: list
    nuc_gaps: list
    interval_a_s: float
    interval_b_s: float
    threshold_s: float
    names: tuple[str, str] = ("a", "b")
    n_frames: tuple[int, int] = (0, 0)
    nuc_gap_s: float = 1.5
    threshold_auto: bool = True
    warnings: list = field(default_factory=list)

    @property
    def slower(self) -> str:
        """Name of the stream whose frames are paired (the one with the longer frame interval)."""
        return self.names[0] if self.interval_a_s >= self.interval_b_s else self.names[1]

    def summary(self) -> dict:
        """Plain dict (JSON-ready): pairs kept, dropped per stream and why, NUC gaps, median and max |dt|."""
        abs_dt = np.abs([p.dt_s for p in self.pairs]) if self.pairs else np.zeros(0)

        def stream(k, interval):
            return {"frames": self.n_frames[k], "interval_s": interval, "rate_hz": 1.0 / interval,
                    "paired": len(self.pairs)}

        def dropped(frames):
            by_reason = {r: 0 for r in DROP_REASONS}
            for d in frames:
                by_reason[d.reason] += 1
            return {"total": len(frames), "by_reason": {r: n for r, n in by_reason.items() if n}}

        return {
            "schema_version": 1,
            "streams": {self.names[0]: stream(0, self.interval_a_s), self.names[1]: stream(1, self.interval_b_s)},
            "slower_stream": self.slower,
            "threshold_s": self.threshold_s,
            "threshold_auto": self.threshold_auto,
            "nuc_gap_s": self.nuc_gap_s,
            "pairs_kept": len(self.pairs),
            "dropped": {self.names[0]: dropped(self.dropped_a), self.names[1]: dropped(self.dropped_b)},
            "nuc_gaps": [{"stream": g.stream, "start_s": g.start_s, "end_s": g.end_s, "duration_s": g.duration_s}
                         for g in self.nuc_gaps],
            "abs_dt_median_s": float(np.median(abs_dt)) if len(abs_dt) else None,
            "abs_dt_max_s": float(np.max(abs_dt)) if len(abs_dt) else None,
            "warnings": list(self.warnings),
        }


def _check_stamps(stamps_s, name: str) -> np.ndarray:
    stamps = np.asarray(stamps_s, dtype=np.float64)
    if stamps.ndim != 1:
        raise InputError(f"{stamps.shape=} but expected (N,)", key=name, fix="give one stamp per frame")
    if len(stamps) < 2:
        raise InputError(f"{len(stamps)} frame(s), need at least 2", key=name,
                         fix="record more frames (the frame interval is estimated from the stamps)")
    if not np.all(np.isfinite(stamps)):
        k = int(np.flatnonzero(~np.isfinite(stamps))[0])
        raise InputError(f"stamp of frame {k} is {stamps[k]}", key=name, fix="give finite stamps in seconds")
    d = np.diff(stamps)
    if np.any(d <= 0):
        k = int(np.flatnonzero(d <= 0)[0])
        what = "duplicate" if d[k] == 0 else "decreasing"
        raise InputError(f"{what} stamps: frame {k + 1} at {stamps[k + 1]!r} s after frame {k} at {stamps[k]!r} s",
                         key=name, fix="give the frames in capture order, one stamp each")
    return stamps


def find_nuc_gaps(stamps_s: np.ndarray, nuc_gap_s: float, stream: str) -> list[NucGap]:
    """Stamp gaps longer than ``nuc_gap_s`` (s) in one increasing stream of stamps (N,) float seconds."""
    d = np.diff(stamps_s)
    return [NucGap(float(stamps_s[i]), float(stamps_s[i + 1]), stream) for i in np.flatnonzero(d > nuc_gap_s)]


def frame_interval_s(stamps_s: np.ndarray) -> float:
    """Robust frame interval (s) of a stream: the median of its stamp differences."""
    return float(np.median(np.diff(stamps_s)))


def sync_streams(stamps_a_s, stamps_b_s, *, frames_a: Sequence | None = None, frames_b: Sequence | None = None,
                 names: tuple[str, str] = ("a", "b"), options: SyncOptions = SyncOptions()) -> SyncResult:
    """Pair two frame streams by the nearest adjacent time rule, skipping NUC gaps.

    Parameters
    ----------
    stamps_a_s, stamps_b_s : (N,), (M,) float, strictly increasing stamps in seconds on one shared clock
    frames_a, frames_b : labels of the frames (file names, frame ids); default their indices
    names : stream names used in the gaps, the summary and the messages (e.g. ("thermal", "visible"))
    options : :class:`SyncOptions`

    Returns
    -------
    SyncResult
        For each frame of the slower stream, its nearest frame of the other stream within the threshold, such
        that no NUC gap of either stream lies between the two stamps; each frame in at most one pair.

    Raises :class:`InputError` for fewer than 2 frames, non-finite, duplicate or decreasing stamps, and options
    that cannot work (a NUC gap threshold shorter than a frame interval, a non-positive threshold).
    """
    stamps = (_check_stamps(stamps_a_s, names[0]), _check_stamps(stamps_b_s, names[1]))
    labels = []
    for k, frames in enumerate((frames_a, frames_b)):
        if frames is None:
            labels.append(list(range(len(stamps[k]))))
        elif len(frames) != len(stamps[k]):
            raise InputError(f"{len(frames)} frame labels for {len(stamps[k])} stamps", key=names[k],
                             fix="give one label per stamp")
        else:
            labels.append(list(frames))
    given = (options.interval_a_s, options.interval_b_s)
    intervals = [frame_interval_s(s) if g is None else float(g) for s, g in zip(stamps, given)]
    for k in (0, 1):
        if not intervals[k] > 0:
            raise InputError(f"frame interval {intervals[k]} s", key=names[k], fix="give a positive interval")
        if not options.nuc_gap_s > intervals[k]:
            raise InputError(f"NUC gap threshold {options.nuc_gap_s} s is not longer than the frame interval "
                             f"{intervals[k]:.4g} s", key=names[k],
                             fix=f"give a NUC gap threshold above {intervals[k]:.4g} s (e.g. --nuc-gap-s 1.5)")
    slow = 0 if intervals[0] >= intervals[1] else 1
    fast = 1 - slow
    warnings = []
    auto = options.threshold_s is None
    threshold_s = 0.5 * intervals[slow] if auto else float(options.threshold_s)
    if not threshold_s > 0:
        raise InputError(f"threshold {threshold_s} s", key="threshold_s", fix="give a positive threshold or 'auto'")
    if not auto and threshold_s > 0.5 * intervals[slow] * (1 + 1e-9):
        warnings.append(f"threshold {threshold_s * 1e3:.1f} ms is above half the {names[slow]} frame interval "
                        f"({0.5e3 * intervals[slow]:.1f} ms): pairs may be more than half a frame apart")

    gaps_by_stream = [find_nuc_gaps(stamps[k], options.nuc_gap_s, names[k]) for k in (0, 1)]
    gaps = sorted(gaps_by_stream[0] + gaps_by_stream[1])
    gap_start = np.array([g.start_s for g in gaps])
    gap_end = np.array([g.end_s for g in gaps])

    # Candidate pairs: every frame of the faster stream within the threshold of each slower frame (the seed's
    # three adjacent frames n-1, n, n+1 are among them). A candidate whose open stamp interval overlaps a NUC gap
    # (open interval between the last frame before and the first after) would pair across the gap: not eligible.
    ts, tf = stamps[slow], stamps[fast]
    lo = np.searchsorted(tf, ts - threshold_s, side="left")
    hi = np.searchsorted(tf, ts + threshold_s, side="right")
    i_slow = np.repeat(np.arange(len(ts)), hi - lo)
    j_fast = np.concatenate([np.arange(a, b) for a, b in zip(lo, hi)]) if len(i_slow) else np.zeros(0, int)
    j_fast = j_fast.astype(int)
    dt = tf[j_fast] - ts[i_slow]
    keep = np.abs(dt) <= threshold_s  # searchsorted bounds are inclusive already; guard rounding
    i_slow, j_fast, dt = i_slow[keep], j_fast[keep], dt[keep]
    t_lo, t_hi = np.minimum(ts[i_slow], tf[j_fast]), np.maximum(ts[i_slow], tf[j_fast])
    if len(gaps):
        across = np.any((t_lo[:, None] < gap_end[None, :]) & (t_hi[:, None] > gap_start[None, :]), axis=1)
    else:
        across = np.zeros(len(i_slow), bool)

    # Greedy by smallest |dt|: each slower frame takes its nearest eligible partner unless a nearer claim took it.
    used = [np.zeros(len(ts), bool), np.zeros(len(tf), bool)]
    chosen = []
    eligible = np.flatnonzero(~across)
    for e in eligible[np.lexsort((i_slow[eligible], np.abs(dt[eligible])))]:
        i, j = i_slow[e], j_fast[e]
        if not used[0][i] and not used[1][j]:
            used[0][i] = used[1][j] = True
            chosen.append((i, j))
    chosen.sort()
    index_pairs = np.zeros((len(chosen), 2), int)
    for r, (i, j) in enumerate(chosen):
        index_pairs[r, slow], index_pairs[r, fast] = i, j
    index_pairs = index_pairs[np.argsort(index_pairs[:, 0], kind="stable")] if len(chosen) else index_pairs
    pairs = [SyncPair(labels[0][ia], labels[1][ib], float(stamps[0][ia]), float(stamps[1][ib]),
                      float(stamps[1][ib] - stamps[0][ia])) for ia, ib in index_pairs]

    # Why each unpaired frame was dropped.
    has_eligible = [np.zeros(len(ts), bool), np.zeros(len(tf), bool)]
    has_across = [np.zeros(len(ts), bool), np.zeros(len(tf), bool)]
    has_eligible[0][i_slow[~across]] = True
    has_eligible[1][j_fast[~across]] = True
    has_across[0][i_slow[across]] = True
    has_across[1][j_fast[across]] = True
    paired_by_role = {slow: used[0], fast: used[1]}
    role = {slow: 0, fast: 1}
    dropped = []
    for k in (0, 1):
        other = stamps[1 - k]
        other_gaps = gaps_by_stream[1 - k]
        out = []
        for n in np.flatnonzero(~paired_by_role[k]):
            t = stamps[k][n]
            r = role[k]
            if t < other[0] - threshold_s or t > other[-1] + threshold_s:
                reason = "outside_overlap"
            elif any(g.start_s < t < g.end_s for g in other_gaps):
                reason = "inside_nuc_gap"
            elif has_eligible[r][n]:
                reason = "not_nearest"
            elif has_across[r][n]:
                reason = "across_nuc_gap"
            else:
                reason = "beyond_threshold"
            out.append(DroppedFrame(labels[k][n], float(t), reason))
        dropped.append(out)

    n_slow = len(ts)
    if len(pairs) < 0.5 * n_slow:
        span = [f"{names[k]} {stamps[k][0]:.3f}..{stamps[k][-1]:.3f} s" for k in (0, 1)]
        warnings.append(f"only {len(pairs)} of {n_slow} {names[slow]} frames paired (stamps span {span[0]}, "
                        f"{span[1]}): check that both streams are stamped on the same clock and in the same unit")
    return SyncResult(pairs=pairs, index_pairs=index_pairs, dropped_a=dropped[0], dropped_b=dropped[1],
                      nuc_gaps=gaps, interval_a_s=intervals[0], interval_b_s=intervals[1], threshold_s=threshold_s,
                      names=(str(names[0]), str(names[1])), n_frames=(len(stamps[0]), len(stamps[1])),
                      nuc_gap_s=float(options.nuc_gap_s), threshold_auto=auto, warnings=warnings)


# --- reading stamps from files ---------------------------------------------------------------------------------------

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".pgm", ".ppm", ".pnm", ".exr", ".raw", ".npy")
STAMP_UNITS = {"s": 1, "ms": 10**3, "us": 10**6, "ns": 10**9}

_ISO = re.compile(r"^(\d{4})-(\d{2})-(\d{2})[T ](\d{2}):(\d{2}):(\d{2})(?:[.,](\d+))?"
                  r"(Z|[+-]\d{2}(?::?\d{2})?)?$", re.IGNORECASE)
_NUMBER = re.compile(r"^[+]?(\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?$")
_NAME_NUMBER = re.compile(r"\d+(?:\.\d+)?")
_NAME_SEC_NSEC = re.compile(r"(\d{9,10})_(\d{9})\D*$")


@dataclass(frozen=True)
class StampedStream:
    """A stream read from a file: frame labels, stamps (N,) float seconds, and how they were read."""

    path: str
    frames: list
    stamps_s: np.ndarray
    unit: str           # unit of the numeric stamps in the file ("s", "ms", "us", "ns"; ISO stamps are seconds)
    unit_detected: bool


def parse_iso_stamp(text: str) -> float | None:
    """Seconds since the Unix epoch of an ISO 8601 stamp (``2026-12-12T10:00:00.123Z``, ``+02:00`` offsets;
    no zone means UTC), or None if ``text`` is not one. Fractions keep their digits down to nanoseconds."""
    m = _ISO.match(text.strip())
    if not m:
        return None
    y, mo, d, h, mi, s = (int(v) for v in m.groups()[:6])
    frac, zone = m.group(7), m.group(8)
    offset = 0
    if zone and zone.upper() != "Z":
        sign = -1 if zone[0] == "-" else 1
        digits = zone[1:].replace(":", "")
        offset = sign * (int(digits[:2]) * 3600 + (int(digits[2:4]) * 60 if len(digits) > 2 else 0))
    try:
        whole = _dt.datetime(y, mo, d, h, mi, s, tzinfo=_dt.timezone.utc)
    except ValueError:
        return None
    return whole.timestamp() - offset + (float(Decimal("0." + frac)) if frac else 0.0)


def detect_stamp_unit(values: Sequence[Decimal]) -> str:
    """Unit of numeric stamps from their magnitude, assuming Unix-epoch stamps (or seconds from any origin):
    below 1e11 seconds (up to the year 5138), below 1e14 milliseconds, below 1e17 microseconds, else nanoseconds.
    Stamps in ms/us/ns counted from boot rather than the epoch are mis-detected: give the unit explicitly."""
    m = float(max(abs(v) for v in values))
    if m < 1e11:
        return "s"
    if m < 1e14:
        return "ms"
    if m < 1e17:
        return "us"
    return "ns"


def _to_seconds(values: list[Decimal], unit: str) -> np.ndarray:
    scale = Decimal(STAMP_UNITS[unit])
    return np.array([float(v / scale) for v in values], dtype=np.float64)


def read_stamps(path, unit: str = "auto") -> StampedStream:
    """Frame labels and stamps of one stream, from a CSV file or a folder of images.

    CSV: a header ``frame,stamp`` (more columns are allowed and ignored; without a header the first two columns
    are taken as frame, stamp), then one frame a line in capture order; blank lines and ``#`` comments are skipped.
    ``stamp`` is a number (seconds, or ms/us/ns: see ``unit``) or an ISO 8601 stamp such as
    ``2026-12-12T10:00:00.123Z`` (no zone means UTC).

    Folder: every image file (``IMAGE_SUFFIXES``) carries its stamp as the last number of its name:
    ``thermal_1702371600.123456.png``, ``1702371600123456789.png``, ``frame_000123_1702371600.123.png``; a name
    ending in ``SECONDS_NANOSECONDS`` (``1702371600_123456789.png``, the ROS ``sec``/``nsec`` pair) is read as
    both. Frames are ordered by stamp; the label is the file name.

    unit : "auto" (default) detects s/ms/us/ns from the magnitude (:func:`detect_stamp_unit`), or one of those.

    Raises :class:`InputError` naming the file and line (or file name) for a missing path, a line or name without
    a stamp, duplicate or (CSV) decreasing stamps, fewer than 2 frames, or an implausible frame interval.
    """
    path = Path(path)
    if unit != "auto" and unit not in STAMP_UNITS:
        raise InputError(f"stamp unit {unit!r}", fix=f"give one of auto, {', '.join(STAMP_UNITS)}")
    if not path.exists():
        raise InputError("not found", path=str(path),
                         fix="give a frame,stamp CSV file or a folder of images with stamped names")
    if path.is_dir():
        stream = _read_folder(path, unit)
    else:
        stream = _read_csv(path, unit)
    d = np.diff(stream.stamps_s)
    interval = float(np.median(d))
    if not 2e-4 <= interval <= 10.0:
        how = "detected from their magnitude" if stream.unit_detected else "as given"
        raise InputError(f"median frame interval {interval:.6g} s ({1 / interval:.4g} Hz) is implausible for a "
                         f"camera, with numeric stamps read in {stream.unit} ({how})", path=str(path),
                         fix="give the stamp unit with --stamp-unit s|ms|us|ns")
    return stream


def _read_csv(path: Path, unit: str) -> StampedStream:
    from ..model.files import read_bytes

    raw = read_bytes(path, "stamp CSV")   # regular files only (a FIFO is refused, not waited on), bounded size
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise InputError(f"not UTF-8 text ({e.reason} at byte {e.start})", path=str(path),
                         fix="give a frame,stamp CSV file in UTF-8") from None
    rows = []
    i_frame, i_stamp = 0, 1
    header_seen = False
    for lineno, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        cells = [c.strip().strip('"') for c in s.split(",")]
        if not header_seen and not rows:
            header_seen = True
            lower = [c.lower() for c in cells]
            if "frame" in lower or "stamp" in lower:
                if "frame" not in lower or "stamp" not in lower:
                    raise InputError(f"line {lineno}: the header lacks a "
                                     f"'{'frame' if 'frame' not in lower else 'stamp'}' column", path=str(path),
                                     fix="start the file with the header frame,stamp")
                i_frame, i_stamp = lower.index("frame"), lower.index("stamp")
                continue
        if len(cells) <= max(i_frame, i_stamp):
            raise InputError(f"line {lineno} has {len(cells)} column(s), expected frame,stamp", path=str(path),
                             fix="give frame,stamp on every line")
        rows.append((lineno, cells[i_frame], cells[i_stamp]))
    if len(rows) < 2:
        raise InputError(f"{len(rows)} frame(s), need at least 2", path=str(path),
                         fix="give one frame,stamp line per frame of the stream")
    iso, numeric = {}, {}
    for lineno, _, value in rows:
        t = parse_iso_stamp(value)
        if t is not None:
            iso[lineno] = t
            continue
        if not _NUMBER.match(value):
            raise InputError(f"line {lineno}: stamp {excerpt(value, 24)} is neither a number nor an ISO 8601 stamp",
                             path=str(path), fix="give seconds (1702371600.123) or ISO 8601 "
                             "(2026-12-12T10:00:00.123Z)")
        try:
            numeric[lineno] = Decimal(value)
        except InvalidOperation:  # pragma: no cover - the regex admits only valid decimals
            raise InputError(f"line {lineno}: stamp {excerpt(value, 24)}", path=str(path),
                             fix="give a number") from None
    detected = unit == "auto"
    unit_used = (detect_stamp_unit(list(numeric.values())) if numeric else "s") if detected else unit
    if numeric:
        seconds = dict(zip(numeric, _to_seconds(list(numeric.values()), unit_used)))
    else:
        seconds = {}
    stamps = np.array([iso[n] if n in iso else seconds[n] for n, _, _ in rows], dtype=np.float64)
    d = np.diff(stamps)
    bad = np.flatnonzero(d <= 0)
    if len(bad):
        k = int(bad[0])
        (l0, f0, v0), (l1, f1, v1) = rows[k], rows[k + 1]
        what = "duplicate stamp" if d[k] == 0 else "stamp goes back in time"
        raise InputError(f"line {l1}: {what}: frame {excerpt(f1, 24)} at {excerpt(v1, 24)} after frame "
                         f"{excerpt(f0, 24)} at {excerpt(v0, 24)} (line {l0})",
                         path=str(path), fix="list the frames in capture order, each with its own stamp")
    return StampedStream(str(path), [f for _, f, _ in rows], stamps, unit_used, detected)


def _name_stamp(name: str) -> tuple[Decimal, Decimal | None] | None:
    """(number, nanoseconds or None) carried by a file name, or None."""
    stem = name
    for suffix in IMAGE_SUFFIXES:
        if stem.lower().endswith(suffix):
            stem = stem[: -len(suffix)]
            break
    m = _NAME_SEC_NSEC.search(stem)
    if m:
        return Decimal(m.group(1)), Decimal(m.group(2))
    numbers = _NAME_NUMBER.findall(stem)
    if not numbers:
        return None
    return Decimal(numbers[-1]), None


def _read_folder(path: Path, unit: str) -> StampedStream:
    files = sorted(p for p in path.iterdir()
                   if p.is_file() and not p.name.startswith(".") and p.suffix.lower() in IMAGE_SUFFIXES)
    if len(files) < 2:
        raise InputError(f"{len(files)} image file(s), need at least 2", path=str(path),
                         fix=f"give a folder of images ({', '.join(IMAGE_SUFFIXES[:5])}, ...) with stamped names, "
                         "or a frame,stamp CSV file")
    parsed = []
    for p in files:
        stamp = _name_stamp(p.name)
        if stamp is None:
            raise InputError(f"no stamp in the file name {p.name!r}", path=str(path),
                             fix="name each image with its stamp (thermal_1702371600.123456.png, "
                             "1702371600123456789.png) or give a frame,stamp CSV file")
        parsed.append((p.name, *stamp))
    plain = [v for _, v, nsec in parsed if nsec is None]
    detected = unit == "auto"
    unit_used = (detect_stamp_unit(plain) if plain else "s") if detected else unit
    scale = Decimal(STAMP_UNITS[unit_used])
    stamps = np.array([float(v + nsec / Decimal(10**9)) if nsec is not None else float(v / scale)
                       for _, v, nsec in parsed], dtype=np.float64)
    values = [v for _, v, nsec in parsed if nsec is None]
    if len(values) == len(parsed) and all(v == v.to_integral_value() for v in values):
        ints = sorted(int(v) for v in values)
        if all(b - a == 1 for a, b in zip(ints, ints[1:])):
            raise InputError(f"the names carry consecutive frame numbers ({parsed[0][0]!r} ... {parsed[-1][0]!r}), "
                             "not stamps", path=str(path),
                             fix="name each image with its capture stamp, or give a frame,stamp CSV file")
    order = np.argsort(stamps, kind="stable")
    stamps = stamps[order]
    names = [parsed[k][0] for k in order]
    d = np.diff(stamps)
    if np.any(d <= 0):
        k = int(np.flatnonzero(d <= 0)[0])
        raise InputError(f"duplicate stamp {stamps[k]:.9f} s in {names[k]!r} and {names[k + 1]!r}", path=str(path),
                         fix="keep one image per stamp (remove the copy)")
    return StampedStream(str(path), names, stamps, unit_used, detected)
