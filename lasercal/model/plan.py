"""A capture plan ``plan.json`` (FORMATS.md, ``lasercal plan SESSION --json``): the pan-tilt positions to capture
and the accuracy they are predicted to give.

``{"schema_version": 1, "captures": [{"pan_tilt": {PTU: {"pan_rad": .., "tilt_rad": ..}}, ...}],
"predicted_sigma": {CAMERA: {x_m, y_m, z_m, roll_rad, pitch_rad, yaw_rad}}, ...}`` (pan-tilt cameras at
pan = tilt = 0, the registration's uncertainty included). The writer is :func:`plan_json_bytes` /
:func:`write_plan`; :func:`read_plan_positions` reads the positions back (the simulator renders a session of a
plan), from such a file or from a CSV ``pan_rad,tilt_rad`` (one capture per row; an optional ``pan_tilt`` column
names the unit).
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

from ..errors import InputError, ValidationError
from .yamlio import Fields, check_schema_version, to_plain, write_bytes_atomic

SCHEMA_VERSION = 1


def plan_json_bytes(plan: dict) -> bytes:
    """The plan document (a plain mapping in the documented key order) as indented JSON bytes; NaN is refused."""
    plain = to_plain({"schema_version": SCHEMA_VERSION, **plan})
    return (json.dumps(plain, indent=2, allow_nan=False) + "\n").encode()


def write_plan(path, plan: dict) -> Path:
    """Write the plan document atomically (never a half-written file)."""
    return write_bytes_atomic(path, plan_json_bytes(plan))


def _angle(f: Fields, name: str) -> float:
    return float(f.req(name, float))


def _from_json(path: Path) -> list[dict[str, tuple[float, float]]]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise InputError(f"not JSON: {exc.msg} at line {exc.lineno}", path=str(path),
                         fix="give the output of 'lasercal plan SESSION --json' or a pan_rad,tilt_rad CSV") from None
    f = Fields(data, path)
    check_schema_version(f, SCHEMA_VERSION)
    items = f.req("captures", list)
    if not items:
        raise f.error("captures", "has no captures", fix="plan at least one capture")
    out = []
    for i, item in enumerate(items):
        c = Fields(item, path, f"captures[{i}]")
        pt = c.sub("pan_tilt")
        angles = {}
        for name in pt.mapping:
            a = pt.sub(name)
            angles[str(name)] = (_angle(a, "pan_rad"), _angle(a, "tilt_rad"))
            a.done()
        if not angles:
            raise c.error("pan_tilt", "names no pan-tilt", fix="give {PTU: {pan_rad: P, tilt_rad: T}}")
        out.append(angles)
    return out


def _from_csv(path: Path) -> list[dict[str, tuple[float, float]]]:
    with open(path, newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    if not rows or not {"pan_rad", "tilt_rad"} <= set(rows[0]):
        raise ValidationError("expected a CSV with header pan_rad,tilt_rad (and optionally pan_tilt)",
                              path=str(path), fix="write one capture per row, angles in radians")
    out = []
    for i, row in enumerate(rows):
        try:
            pan, tilt = float(row["pan_rad"]), float(row["tilt_rad"])
        except (TypeError, ValueError):
            raise ValidationError(f"row {i + 2}: pan_rad={row['pan_rad']!r}, tilt_rad={row['tilt_rad']!r} are not "
                                  "numbers", path=str(path), fix="write angles in radians") from None
        out.append({(row.get("pan_tilt") or "ptu").strip(): (pan, tilt)})
    return out


def read_plan_positions(path) -> list[dict[str, tuple[float, float]]]:
    """Per capture ``{pan-tilt name: (pan_rad, tilt_rad)}`` from a plan JSON or a ``pan_rad,tilt_rad`` CSV."""
    path = Path(path)
    if not path.is_file():
        raise InputError("file not found", path=str(path), fix="give a plan from 'lasercal plan SESSION --json "
                         "--out plan.json' or a CSV with header pan_rad,tilt_rad")
    if path.suffix.lower() == ".csv":
        return _from_csv(path)
    return _from_json(path)
