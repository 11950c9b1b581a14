"""The thermal 3D model ``MODEL.ply`` written by ``lasercal colorize`` (FORMATS.md "Commands added"): a typed
record, an atomic binary-PLY writer and a strict reader.

Properties, in this order (binary little endian, one vertex per scan point, the scan's order):
``x y z`` (double, body frame, metres), ``temperature_k`` (float: kelvin through the robot file's radiometry, or
raw counts without it, as the header comments say; NaN where no thermal image sees the point), ``red green blue``
(uchar, 0 where no visible image sees it), ``n_views`` (uchar: images that saw the point, capped at 255) and
``temperature_std_k`` (float: weighted standard deviation of the thermal views, same unit; NaN where unseen).
open3d (``o3d.t.io.read_point_cloud``) and CloudCompare read every property (CloudCompare as scalar fields).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError

PROPERTIES = (("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("temperature_k", "<f4"), ("red", "u1"), ("green", "u1"),
              ("blue", "u1"), ("n_views", "u1"), ("temperature_std_k", "<f4"))
PLY_TYPES = {"<f8": "double", "<f4": "float", "u1": "uchar"}
UNITS = ("kelvin", "counts")
_CHUNK_ROWS = 1 << 20  # rows per write: bounds the structured buffer to about 40 MB


@dataclass(frozen=True, eq=False)
class ThermalModel:
    """Scan points in the body frame with what the cameras saw there.

    points_body : (N, 3) float64, metres, body frame
    temperature_k : (N,) float32, kelvin (``unit == "kelvin"``) or counts; NaN where no thermal view
    rgb : (N, 3) uint8, 0 where no visible view
    n_views : (N,) uint8 images that saw each point
    temperature_std_k : (N,) float32 spread of the thermal views (same unit), NaN where unseen
    unit : "kelvin" | "counts"
    body_frame : name of the body frame
    comments : header lines (provenance)
    """

    points_body: np.ndarray
    temperature_k: np.ndarray
    rgb: np.ndarray
    n_views: np.ndarray
    temperature_std_k: np.ndarray
    unit: str = "kelvin"
    body_frame: str = "base_link"
    comments: tuple[str, ...] = field(default_factory=tuple)

    def __post_init__(self):
        n = len(self.points_body)
        shapes = {"points_body": (n, 3), "temperature_k": (n,), "rgb": (n, 3), "n_views": (n,),
                  "temperature_std_k": (n,)}
        for name, shape in shapes.items():
            a = np.asarray(getattr(self, name))
            if a.shape != shape:
                raise ValueError(f"{name}.shape={a.shape} but expected {shape}")
        if self.unit not in UNITS:
            raise ValueError(f"unit={self.unit!r} but expected one of {UNITS}")

    @property
    def n_points(self) -> int:
        return len(self.points_body)


def _header(model: ThermalModel) -> bytes:
    unit = ("kelvin (T = offset_k + kelvin_per_count * count, the robot file's radiometry)" if model.unit == "kelvin"
            else "raw counts (the robot file gives no radiometry for the thermal camera)")
    lines = ["ply", "format binary_little_endian 1.0",
             f"comment lasercal thermal model, body frame {model.body_frame}, metres",
             f"comment temperature_k: {unit}; NaN where no thermal image sees the point",
             "comment red green blue: visible colour, 0 where no visible image sees the point; n_views: images",
             f"comment temperature_unit {model.unit}"]
    lines += [f"comment {c}" for c in model.comments]
    lines += [f"element vertex {model.n_points}"]
    lines += [f"property {PLY_TYPES[t]} {name}" for name, t in PROPERTIES]
    lines.append("end_header")
    for line in lines:
        if "\n" in line or "\r" in line:
            raise ValueError(f"PLY header line {line!r} has a line break")
    return ("\n".join(lines) + "\n").encode("ascii", errors="replace")


def write_thermal_model(path, model: ThermalModel) -> Path:
    """Write ``model`` as binary PLY, atomically (a temp file beside ``path``, renamed over it when complete)."""
    from .yamlio import _write_atomic

    dtype = np.dtype(list(PROPERTIES))

    def write(f):
        f.write(_header(model))
        buf = np.empty(min(_CHUNK_ROWS, max(model.n_points, 1)), dtype=dtype)
        for s in range(0, model.n_points, _CHUNK_ROWS):
            e = min(model.n_points, s + _CHUNK_ROWS)
            b = buf[:e - s]
            p = model.points_body[s:e]
            b["x"], b["y"], b["z"] = p[:, 0], p[:, 1], p[:, 2]
            b["temperature_k"] = model.temperature_k[s:e]
            rgb = model.rgb[s:e]
            b["red"], b["green"], b["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
            b["n_views"] = model.n_views[s:e]
            b["temperature_std_k"] = model.temperature_std_k[s:e]
            f.write(b.tobytes())

    return _write_atomic(path, write, binary=True)


def read_thermal_model(path) -> ThermalModel:
    """Read a PLY written by :func:`write_thermal_model` (strict: the properties and their types must match)."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = []
            while True:
                line = f.readline()
                if not line:
                    raise InputError("no end_header line", path=str(path), fix="write it with lasercal colorize")
                text = line.decode("ascii", errors="replace").strip()
                head.append(text)
                if text == "end_header":
                    break
            body = f.read()
    except OSError as e:
        raise InputError(f"cannot read: {e.strerror}", path=str(path), fix="check the path") from None
    if head[:2] != ["ply", "format binary_little_endian 1.0"]:
        raise InputError("not a binary little-endian PLY", path=str(path), fix="write it with lasercal colorize")
    props = [tuple(h.split()[1:3]) for h in head if h.startswith("property ")]
    want = [(PLY_TYPES[t], name) for name, t in PROPERTIES]
    if props != want:
        raise InputError(f"properties {props} are not those of a lasercal thermal model", path=str(path),
                         fix="write it with lasercal colorize")
    counts = [int(h.split()[2]) for h in head if h.startswith("element vertex ")]
    unit = next((h.split()[2] for h in head if h.startswith("comment temperature_unit ")), "kelvin")
    frame = "base_link"
    for h in head:
        if h.startswith("comment lasercal thermal model, body frame "):
            frame = h.split("body frame ", 1)[1].split(",")[0]
    dtype = np.dtype(list(PROPERTIES))
    if len(counts) != 1 or len(body) != counts[0] * dtype.itemsize:
        raise InputError(f"holds {len(body)} bytes of vertices but the header says {counts} vertices of "
                         f"{dtype.itemsize} bytes", path=str(path), fix="the file is truncated: write it again")
    a = np.frombuffer(body, dtype=dtype)
    comments = tuple(h[len("comment "):] for h in head if h.startswith("comment ")
                     and not h.startswith(("comment lasercal thermal model", "comment temperature_k:",
                                           "comment red green blue", "comment temperature_unit")))
    return ThermalModel(points_body=np.column_stack([a["x"], a["y"], a["z"]]),
                        temperature_k=a["temperature_k"].copy(), rgb=np.column_stack([a["red"], a["green"], a["blue"]]),
                        n_views=a["n_views"].copy(), temperature_std_k=a["temperature_std_k"].copy(),
                        unit=unit if unit in UNITS else "kelvin", body_frame=frame, comments=comments)
