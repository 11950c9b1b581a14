"""Sizes read from scan file headers checked against the file before anything is allocated.

A header can claim anything: an E57 whose XML says 10^12 records for a 1,000-point scan (21.8 TiB asked of the
allocator), a LAS header of 4e9 points for 100, a binary PLY of 100,000 vertices with the data of 10 (open3d then
pads with 99,990 made-up zeros), a PCD whose POINTS exceed its data. Each reader of :mod:`lasercal.scan.read` calls
one function of this module with the header it has parsed (or the path) before it allocates; each raises
:class:`lasercal.errors.InputError` naming the file, the claimed count and what the file can hold.

The bound is the smallest number of bytes a record can take in that format (E57: the bit-packed width of its
prototype's fields; PLY, PCD, LAS: the fixed record size), and, for every format, the memory the points would take
against the machine's memory (:data:`MEMORY_FRACTION`).
"""

from __future__ import annotations

import math
import os
import struct
from pathlib import Path

from ..errors import InputError

MEMORY_FRACTION = 0.75
"""Largest share of the machine's physical memory the points of one scan may claim (x, y, z float64 and per-point
fields: about 40 bytes a point), so that a lying header is refused instead of swapping the machine to a halt."""
POINT_BYTES_IN_MEMORY = 40
"""Bytes lasercal keeps per point (x, y, z float64, intensity float32, colour, grid indices, masks)."""
LAZ_MAX_RATIO = 100.0
"""Largest LAZ compression ratio believed (LASzip reaches 5-15x on TLS data): a count beyond it is a lying header."""
ASCII_MIN_BYTES_PER_FIELD = 2
"""An ASCII value takes at least one digit and one separator."""

_PLY_TYPES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
              "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}


def _too_large(path, what: str, claimed: float, holds: float, fix: str = "the file is truncated or its header "
               "is wrong: export the scan again") -> InputError:
    return InputError(f"the header claims {claimed:,.0f} {what} but the file holds data for at most "
                      f"{max(holds, 0):,.0f}", path=str(path), fix=fix)


def memory_bytes() -> int | None:
    """Physical memory of this machine in bytes (None when it cannot be told)."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return None


def check_point_memory(path, n_points: int) -> None:
    """Refuse a scan whose points would take more than :data:`MEMORY_FRACTION` of the machine's memory."""
    mem = memory_bytes()
    if mem is None:
        return
    need = float(n_points) * POINT_BYTES_IN_MEMORY
    if need > MEMORY_FRACTION * mem:
        raise InputError(f"the header claims {n_points:,} points, {need / 1e9:.1f} GB in memory, more than this "
                         f"machine's {mem / 1e9:.1f} GB allow", path=str(path),
                         fix="crop or subsample the scan (CloudCompare: Edit > Subsample) and export it again")


# --- E57 -------------------------------------------------------------------------------------------------------------

def e57_record_bits(prototype) -> int:
    """Smallest number of bits one record of a compressed vector with this prototype takes (libE57's bit-pack
    codec: Float 32 or 64 bits, Integer and ScaledInteger ceil(log2(max - min + 1)) bits, strings at least 8)."""
    bits = 0
    for i in range(prototype.childCount()):
        node = prototype[prototype.get(i).elementName()]  # by name: pye57 returns the typed node
        kind = type(node).__name__
        if kind == "FloatNode":
            bits += 32 if "SINGLE" in str(node.precision()) else 64
        elif kind in ("IntegerNode", "ScaledIntegerNode"):
            span = int(node.maximum()) - int(node.minimum()) + 1
            bits += math.ceil(math.log2(span)) if span > 1 else 0
        elif kind == "StringNode":
            bits += 8
        elif kind == "StructureNode":
            bits += e57_record_bits(node)
    return bits


def check_e57_counts(path, prototypes, counts) -> None:
    """``counts[i]`` records of ``prototypes[i]`` (the StructureNode of each scan's points) must fit the file:
    sum(count * record bits / 8) <= file size, and the points the machine's memory."""
    size = Path(path).stat().st_size
    need_bits = 0.0
    for proto, n in zip(prototypes, counts):
        if n < 0:
            raise InputError(f"the header claims {n} records", path=str(path), fix="export the scan again")
        need_bits += float(n) * e57_record_bits(proto)
    if need_bits / 8 > size:
        per = need_bits / max(sum(counts), 1)
        holds = size * 8 / per if per > 0 else 0
        raise _too_large(path, "points (E57 recordCount)", sum(counts), holds)
    check_point_memory(path, int(sum(counts)))


# --- PLY -------------------------------------------------------------------------------------------------------------

def check_ply(path) -> None:
    """The elements a PLY header declares must fit the data after it (binary: the fixed record sizes; ASCII: at
    least :data:`ASCII_MIN_BYTES_PER_FIELD` a value)."""
    path = Path(path)
    with open(path, "rb") as fh:
        head = fh.read(1 << 16)
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        return  # the reader reports what it is
    nl = head.find(b"\n", end)
    header_len = (nl + 1) if nl >= 0 else len(head)
    fmt, elements = None, []
    for raw in head[:end].split(b"\n"):
        tok = raw.decode("ascii", errors="replace").split()
        if not tok:
            continue
        if tok[0] == "format" and len(tok) > 1:
            fmt = tok[1]
        elif tok[0] == "element" and len(tok) >= 3:
            try:
                elements.append([tok[1], int(tok[2]), 0, 0])
            except ValueError:
                raise InputError(f"the header's element count {tok[2][:20]!r} is not a number", path=str(path),
                                 fix="export the scan again") from None
        elif tok[0] == "property" and elements and len(tok) >= 3:
            if tok[1] == "list" and len(tok) >= 5:
                elements[-1][2] += _PLY_TYPES.get(tok[2], 1)  # the count of an empty list, at least
            else:
                elements[-1][2] += _PLY_TYPES.get(tok[1], 1)
            elements[-1][3] += 1
    data = path.stat().st_size - header_len
    if any(e[1] < 0 for e in elements):
        raise InputError("the header declares a negative element count", path=str(path), fix="export the scan again")
    if fmt and fmt.startswith("binary"):
        need = sum(n * rec for _, n, rec, _ in elements)
        per = sum(rec for _, _, rec, _ in elements[:1]) or 1
    else:
        need = sum(n * ASCII_MIN_BYTES_PER_FIELD * nprops for _, n, _, nprops in elements)
        per = ASCII_MIN_BYTES_PER_FIELD * (elements[0][3] if elements else 1) or 1
    if need > data:
        first = elements[0] if elements else ("vertex", 0)
        raise _too_large(path, f"{first[0]} records", first[1], data / per)
    vertices = next((n for name, n, _, _ in elements if name == "vertex"), 0)
    check_point_memory(path, vertices)


# --- PCD -------------------------------------------------------------------------------------------------------------

def check_pcd(path) -> None:
    """POINTS (or WIDTH x HEIGHT) of a PCD header must fit its data: binary the record size, binary_compressed
    its stored sizes, ASCII at least :data:`ASCII_MIN_BYTES_PER_FIELD` a value."""
    path = Path(path)
    with open(path, "rb") as fh:
        head = fh.read(1 << 16)
    keys, header_len = {}, None
    pos = 0
    for raw in head.split(b"\n"):
        pos += len(raw) + 1
        tok = raw.decode("ascii", errors="replace").split()
        if not tok or tok[0].startswith("#"):
            continue
        keys[tok[0].upper()] = tok[1:]
        if tok[0].upper() == "DATA":
            header_len = pos
            break
    if header_len is None or "FIELDS" not in keys:
        return  # the reader reports what it is
    try:
        sizes = [int(v) for v in keys.get("SIZE", [])]
        counts = [int(v) for v in keys.get("COUNT", ["1"] * len(sizes))]
        width = int(keys.get("WIDTH", ["0"])[0])
        height = int(keys.get("HEIGHT", ["1"])[0])
        points = int(keys["POINTS"][0]) if "POINTS" in keys else width * height
    except (ValueError, IndexError):
        raise InputError("the header's SIZE / COUNT / WIDTH / HEIGHT / POINTS are not whole numbers", path=str(path),
                         fix="export the scan again") from None
    if points < 0 or width < 0 or height < 0:
        raise InputError("the header declares a negative size", path=str(path), fix="export the scan again")
    record = sum(s * c for s, c in zip(sizes, counts)) or 1
    data = path.stat().st_size - header_len
    kind = (keys.get("DATA") or ["ascii"])[0].lower()
    if kind == "binary":
        if points * record > data:
            raise _too_large(path, "points (POINTS)", points, data / record)
    elif kind == "binary_compressed":
        import struct

        with open(path, "rb") as fh:
            fh.seek(header_len)
            sizes_raw = fh.read(8)
        if len(sizes_raw) < 8:
            raise _too_large(path, "points (POINTS)", points, 0)
        compressed, uncompressed = struct.unpack("<II", sizes_raw)
        if compressed > data - 8 or uncompressed != points * record:
            raise InputError(f"the header claims {points:,} points of {record} bytes but the compressed block says "
                             f"{uncompressed:,} bytes ({compressed:,} stored of {max(data - 8, 0):,})",
                             path=str(path), fix="the file is truncated or its header is wrong: export it again")
    else:
        n_values = sum(counts) or len(keys["FIELDS"])
        if points * ASCII_MIN_BYTES_PER_FIELD * n_values > data:
            raise _too_large(path, "points (POINTS)", points, data / (ASCII_MIN_BYTES_PER_FIELD * n_values))
    check_point_memory(path, points)


# --- LAS / LAZ -------------------------------------------------------------------------------------------------------

LAS_VLR_HEADER_BYTES = 54
"""Size of a variable length record's header (LAS 1.0-1.4): the least each VLR takes between header and points."""
LAS_EVLR_HEADER_BYTES = 60
"""Size of an extended VLR's header (LAS 1.4)."""


def _check_las_records(path: Path) -> None:
    """The header size, offset to the points and VLR / EVLR counts of a LAS public header must fit the file (a
    spliced header claiming 842 million VLRs makes laspy loop and allocate for minutes)."""
    size = path.stat().st_size
    with open(path, "rb") as fh:
        head = fh.read(375)
    if len(head) < 227 or head[:4] != b"LASF":
        return   # not a LAS header: laspy's own error line says why
    header_bytes, offset, n_vlr = struct.unpack_from("<HII", head, 94)
    if header_bytes > size or offset > size:
        raise InputError(f"the header says {header_bytes} header bytes and points at byte {offset:,}, but the file "
                         f"has {size:,} bytes", path=str(path), fix="the file is truncated or its header is wrong: "
                         "export it again")
    if header_bytes + n_vlr * LAS_VLR_HEADER_BYTES > max(offset, header_bytes):
        raise _too_large(path, "variable length records", n_vlr,
                         max(offset - header_bytes, 0) / LAS_VLR_HEADER_BYTES)
    if head[25] >= 4 and len(head) >= 247:
        evlr_start, n_evlr = struct.unpack_from("<QI", head, 235)
        if n_evlr and evlr_start + n_evlr * LAS_EVLR_HEADER_BYTES > size:
            raise _too_large(path, "extended variable length records", n_evlr,
                             max(size - evlr_start, 0) / LAS_EVLR_HEADER_BYTES)


def check_las(path) -> None:
    """The point count of a LAS header must fit the file (offset to the points + count x record length); for LAZ
    within :data:`LAZ_MAX_RATIO` of the file size."""
    import laspy

    path = Path(path)
    _check_las_records(path)   # before laspy: it loops over (and allocates for) the header's VLR count as given
    try:
        with laspy.open(str(path)) as reader:
            header = reader.header
            n = int(header.point_count)
            record = int(header.point_format.size)
            offset = int(header.offset_to_point_data)
            compressed = bool(getattr(header, "are_points_compressed", path.suffix.lower() == ".laz"))
    except Exception:  # noqa: BLE001 - a header laspy cannot parse: the reader's own error line says why
        return
    size = path.stat().st_size
    if compressed:
        if n * record > LAZ_MAX_RATIO * size:
            raise _too_large(path, "points", n, LAZ_MAX_RATIO * size / max(record, 1))
    elif offset + n * record > size:
        raise _too_large(path, "points", n, (size - offset) / max(record, 1))
    check_point_memory(path, n)
