"""The thermal 3D model as E57 (ASTM E2807), the same fields as the PLY (lasercal.model.thermal_model), written
with pye57's bindings of libE57Format and read back strictly.

One ``data3D`` entry, ``name`` "lasercal thermal model", identity pose (the points are in the body frame, named in
``description``), one record per scan point in the scan's order:

- ``cartesianX/Y/Z``: double, metres, body frame;
- ``colorRed/Green/Blue``: integers 0-255 (``colorLimits`` 0-255), ``colorInvalidState`` 1 where the colour is
  0 0 0, which the thermal model (as the PLY) uses for "no visible image saw the point" (so a pure black pixel that
  a visible image did see is marked invalid too);
- extension fields of the namespace ``lasercal`` (:data:`NAMESPACE_URI`, registered in the file):
  ``lasercal:temperature_k`` (single float: kelvin, or counts without radiometry, as ``description`` says; NaN
  where no thermal image saw the point), ``lasercal:temperature_std_k`` (single float, NaN where unseen) and
  ``lasercal:n_views`` (integer 0-255).

Readers that do not know the extension (CloudCompare, PDAL) still get the points and colours; the temperature is
in the extension fields.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from ..errors import InputError
from .thermal_model import UNITS, ThermalModel

NAMESPACE_PREFIX = "lasercal"
NAMESPACE_URI = "https://github.com/lasercal/lasercal/e57/thermal-model/1"
SCAN_NAME = "lasercal thermal model"
CHUNK_POINTS = 1 << 20
"""Records per libE57 call: bounds the scratch buffers to about 40 MB whatever the model's size."""
_INT = np.dtype("q")  # pye57's binding takes 'q' (long long) as int64
EXTRA = (("temperature_k", np.float32), ("temperature_std_k", np.float32))


def _float(lib, imf, single: bool, value: float = 0.0):
    if single:
        return lib.FloatNode(imf, value, lib.E57_SINGLE, float(lib.E57_FLOAT_MIN), float(lib.E57_FLOAT_MAX))
    return lib.FloatNode(imf, value, lib.E57_DOUBLE, float(lib.E57_DOUBLE_MIN), float(lib.E57_DOUBLE_MAX))


def _struct(lib, imf, **children):
    node = lib.StructureNode(imf)
    for key, child in children.items():
        node.set(key, child)
    return node


def write_thermal_model_e57(path, model: ThermalModel) -> Path:
    """Write ``model`` as E57, atomically (a temporary file beside ``path``, renamed over it when complete)."""
    import pye57

    from ..errors import OutputError

    lib = pye57.libe57
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.resolve().parent)
        os.close(fd)
        os.remove(tmp)                      # libE57 creates the file itself
    except OSError as e:
        raise OutputError(f"cannot write: {e.strerror}", path=str(path),
                          fix="check the folder and permissions") from None
    try:
        with pye57.E57(tmp, mode="w") as e57:
            imf = e57.image_file
            imf.extensionsAdd(NAMESPACE_PREFIX, NAMESPACE_URI)
            _write_points(e57, lib, imf, model)
        with open(tmp, "rb") as f:          # durable before it replaces an earlier model
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        if os.path.exists(tmp):
            os.remove(tmp)
        if isinstance(e, Exception) and not isinstance(e, (ValueError, TypeError)):
            # OSError, or libE57's own exceptions (a full disk, a failed write)
            raise OutputError(f"cannot write the E57 file: {e}", path=str(path),
                              fix="check disk space and permissions; the previous file, if any, is intact") from None
        raise
    return path


def _write_points(e57, lib, imf, model: ThermalModel) -> None:
    import uuid

    n = model.n_points
    unit = "kelvin" if model.unit == "kelvin" else "counts"
    node = lib.StructureNode(imf)
    node.set("guid", lib.StringNode(imf, "{%s}" % uuid.uuid4()))
    node.set("name", lib.StringNode(imf, SCAN_NAME))
    node.set("description", lib.StringNode(
        imf, f"body frame {model.body_frame}, metres; temperature_unit {unit}; " + "; ".join(model.comments)))
    identity = {"w": 1.0, "x": 0.0, "y": 0.0, "z": 0.0}
    node.set("pose", _struct(lib, imf, rotation=_struct(lib, imf, **{k: _float(lib, imf, False, v)
                                                                      for k, v in identity.items()}),
                             translation=_struct(lib, imf, **{k: _float(lib, imf, False) for k in "xyz"})))
    node.set("colorLimits", _struct(lib, imf, **{f"color{c}{m}": lib.IntegerNode(imf, v, 0, 255)
                                                 for c in ("Red", "Green", "Blue")
                                                 for m, v in (("Minimum", 0), ("Maximum", 255))}))
    record = {f"cartesian{a}": _float(lib, imf, False) for a in "XYZ"}
    record.update({f"color{c}": lib.IntegerNode(imf, 0, 0, 255) for c in ("Red", "Green", "Blue")})
    record["colorInvalidState"] = lib.IntegerNode(imf, 0, 0, 1)
    record.update({f"{NAMESPACE_PREFIX}:{name}": _float(lib, imf, True) for name, _ in EXTRA})
    record[f"{NAMESPACE_PREFIX}:n_views"] = lib.IntegerNode(imf, 0, 0, 255)
    points = lib.CompressedVectorNode(imf, _struct(lib, imf, **record), lib.VectorNode(imf, True))
    node.set("points", points)
    e57.data3d.append(node)

    cap = max(1, min(n, CHUNK_POINTS))
    bufs = {f"cartesian{a}": np.zeros(cap, np.float64) for a in "XYZ"}
    bufs.update({f"color{c}": np.zeros(cap, _INT) for c in ("Red", "Green", "Blue")})
    bufs["colorInvalidState"] = np.zeros(cap, _INT)
    bufs.update({f"{NAMESPACE_PREFIX}:{name}": np.zeros(cap, t) for name, t in EXTRA})
    bufs[f"{NAMESPACE_PREFIX}:n_views"] = np.zeros(cap, _INT)
    sdb = lib.VectorSourceDestBuffer()
    for key, arr in bufs.items():
        sdb.append(lib.SourceDestBuffer(imf, key, arr, cap, True, True))
    writer = points.writer(sdb)
    try:
        for s in range(0, n, cap):
            e = min(n, s + cap)
            m = e - s
            p = model.points_body[s:e]
            for k, a in enumerate("XYZ"):
                bufs[f"cartesian{a}"][:m] = p[:, k]
            rgb = model.rgb[s:e]
            for k, c in enumerate(("Red", "Green", "Blue")):
                bufs[f"color{c}"][:m] = rgb[:, k]
            bufs["colorInvalidState"][:m] = ~rgb.any(axis=1)
            bufs[f"{NAMESPACE_PREFIX}:temperature_k"][:m] = model.temperature_k[s:e]
            bufs[f"{NAMESPACE_PREFIX}:temperature_std_k"][:m] = model.temperature_std_k[s:e]
            bufs[f"{NAMESPACE_PREFIX}:n_views"][:m] = model.n_views[s:e]
            writer.write(m)
    finally:
        writer.close()


def read_thermal_model_e57(path) -> ThermalModel:
    """Read an E57 written by :func:`write_thermal_model_e57` (strict: its fields must be there)."""
    import pye57

    lib = pye57.libe57
    path = Path(path)
    fix = "write it with lasercal colorize --out MODEL.e57"
    try:
        e57 = pye57.E57(str(path))
    except Exception as exc:  # libE57 raises its own exception types
        raise InputError(f"cannot read as E57 ({exc})", path=str(path), fix=fix) from None
    try:
        imf = e57.image_file
        data3d = e57.data3d
        if data3d.childCount() != 1:
            raise InputError(f"holds {data3d.childCount()} scans, a thermal model has one", path=str(path), fix=fix)
        node = lib.StructureNode(data3d.get(0))
        if not node.isDefined("name") or lib.StringNode(node.get("name")).value() != SCAN_NAME:
            raise InputError("is not a lasercal thermal model (data3D[0]/name)", path=str(path), fix=fix)
        desc = lib.StringNode(node.get("description")).value() if node.isDefined("description") else ""
        points = lib.CompressedVectorNode(node.get("points"))
        proto = lib.StructureNode(points.prototype())
        keys = [f"cartesian{a}" for a in "XYZ"] + [f"color{c}" for c in ("Red", "Green", "Blue")]
        keys += [f"{NAMESPACE_PREFIX}:{name}" for name, _ in EXTRA] + [f"{NAMESPACE_PREFIX}:n_views"]
        missing = [k for k in keys if not proto.isDefined(k)]
        if missing:
            raise InputError(f"has no field(s) {', '.join(missing)}", path=str(path), fix=fix)
        n = int(points.childCount())
        out = {f"cartesian{a}": np.empty(n, np.float64) for a in "XYZ"}
        out.update({f"color{c}": np.empty(n, np.uint8) for c in ("Red", "Green", "Blue")})
        out.update({f"{NAMESPACE_PREFIX}:{name}": np.empty(n, t) for name, t in EXTRA})
        out[f"{NAMESPACE_PREFIX}:n_views"] = np.empty(n, np.uint8)
        cap = max(1, min(n, CHUNK_POINTS))
        scratch = {k: np.empty(cap, np.float64 if k.startswith("cartesian") else
                               np.float32 if k.endswith("_k") else _INT) for k in keys}
        sdb = lib.VectorSourceDestBuffer()
        for key, arr in scratch.items():
            sdb.append(lib.SourceDestBuffer(imf, key, arr, cap, True, True))
        reader = points.reader(sdb)
        try:
            done = 0
            while done < n:
                got = reader.read()
                if got == 0:
                    break
                for key in keys:
                    out[key][done:done + got] = scratch[key][:got]
                done += got
        finally:
            reader.close()
    finally:
        e57.close()
    if done != n:
        raise InputError(f"holds {done} of its {n} records", path=str(path), fix="the file is truncated: " + fix)
    unit = desc.split("temperature_unit ", 1)[1].split(";")[0].strip() if "temperature_unit " in desc else "kelvin"
    frame = desc.split("body frame ", 1)[1].split(",")[0] if desc.startswith("body frame ") else "base_link"
    return ThermalModel(points_body=np.column_stack([out[f"cartesian{a}"] for a in "XYZ"]),
                        temperature_k=out[f"{NAMESPACE_PREFIX}:temperature_k"],
                        rgb=np.column_stack([out[f"color{c}"] for c in ("Red", "Green", "Blue")]),
                        n_views=out[f"{NAMESPACE_PREFIX}:n_views"],
                        temperature_std_k=out[f"{NAMESPACE_PREFIX}:temperature_std_k"],
                        unit=unit if unit in UNITS else "kelvin", body_frame=frame)
