"""Files that lie, bomb or point elsewhere, made by the tests themselves (nothing copied from other projects).

Each maker writes one hostile file into a folder and returns its path; ``demo_session`` writes a session.yaml that
uses the bundled demo's robot, scan and images in place, with changes, so a test can break one thing at a time.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "scans" / "roaz2_demo"
ROBOT = ROOT / "robots" / "roaz2.yaml"


def demo_session(folder: Path, edit=None, name: str = "session.yaml") -> Path:
    """The demo's session.yaml with absolute paths (robot, scan, images in place) into ``folder``; ``edit(data)``
    may change the parsed document first."""
    folder.mkdir(parents=True, exist_ok=True)
    data = yaml.safe_load((DEMO / "session.yaml").read_text())
    data["robot"] = str(ROBOT)
    data["scan"]["file"] = str(DEMO / data["scan"]["file"])
    for cap in data["captures"]:
        cap["images"] = {k: str(DEMO / v) for k, v in cap["images"].items()}
    if edit is not None:
        edit(data)
    path = folder / name
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def yaml_bomb(path: Path, levels: int = 9) -> Path:
    """A "billion laughs" YAML document: 9 levels of 9 aliases, 2 KB, 10^9 values expanded."""
    lines = ['a0: &a0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    for i in range(1, levels + 1):
        lines.append(f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 9) + "]")
    lines.append(f"schema_version: *a{levels}")
    path.write_text("\n".join(lines) + "\n")
    return path


def yaml_deep(path: Path, depth: int = 10_000) -> Path:
    path.write_text("schema_version: 1\nrobot: " + "[" * depth + "]" * depth + "\n")
    return path


def png_header(path: Path, width: int, height: int, bit_depth: int = 8) -> Path:
    """A PNG whose IHDR declares width x height (one tiny, valid-CRC IDAT that does not hold them)."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, 0, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64))
                     + chunk(b"IEND", b""))
    return path


def tiff_strip(path: Path, width: int = 20000, height: int = 20000, strip_bytes: int = 800_000_000) -> Path:
    """A ~200-byte uncompressed 16-bit TIFF claiming one strip of ``strip_bytes``."""
    entries = [(256, 4, 1, width), (257, 4, 1, height), (258, 3, 1, 16), (259, 3, 1, 1), (262, 3, 1, 1),
               (273, 4, 1, 8 + 2 + 12 * 10 + 4), (277, 3, 1, 1), (278, 4, 1, height), (279, 4, 1, strip_bytes),
               (284, 3, 1, 1)]
    ifd = struct.pack("<H", len(entries))
    for tag, typ, count, value in entries:
        ifd += struct.pack("<HHI", tag, typ, count) + (struct.pack("<HH", value, 0) if typ == 3
                                                         else struct.pack("<I", value))
    path.write_bytes(b"II*\x00" + struct.pack("<I", 8) + ifd + struct.pack("<I", 0) + b"\0" * 64)
    return path


def ply_lying(path: Path, claimed: int = 100_000, real: int = 10) -> Path:
    """A binary PLY whose header says ``claimed`` vertices while its data holds ``real``."""
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {claimed}\nproperty double x\n"
              f"property double y\nproperty double z\nend_header\n").encode()
    xyz = np.random.default_rng(0).uniform(1, 5, (real, 3)).astype("<f8")
    path.write_bytes(header + xyz.tobytes())
    return path


def pcd_lying(path: Path, claimed: int = 100_000, real: int = 10) -> Path:
    header = (f"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {claimed}\n"
              f"HEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {claimed}\nDATA binary\n").encode()
    xyz = np.random.default_rng(0).uniform(1, 5, (real, 3)).astype("<f4")
    path.write_bytes(header + xyz.tobytes())
    return path


def las_lying(path: Path, claimed: int = 4_000_000_000, real: int = 100) -> Path:
    """A LAS 1.2 file of ``real`` points whose header says ``claimed``."""
    import laspy

    las = laspy.create(point_format=0, file_version="1.2")
    rng = np.random.default_rng(0)
    las.x, las.y, las.z = (rng.uniform(0, 10, real) for _ in range(3))
    las.write(str(path))
    data = bytearray(path.read_bytes())
    data[107:111] = struct.pack("<I", claimed)     # legacy number of point records (LAS 1.2 header)
    path.write_bytes(bytes(data))
    return path


def las_many_vlrs(path: Path, claimed: int = 842_478_385) -> Path:
    """A LAS 1.2 file of 100 points whose header claims ``claimed`` variable length records (found by the fuzzer:
    laspy loops over the count as given, for minutes and gigabytes)."""
    las_lying(path, claimed=100, real=100)
    data = bytearray(path.read_bytes())
    data[100:104] = struct.pack("<I", claimed)     # number of variable length records
    path.write_bytes(bytes(data))
    return path


# --- E57 ----------------------------------------------------------------------------------------------------------

def _crc32c_table():
    table = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0x82F63B78 if c & 1 else c >> 1
        table.append(c)
    return table


_CRC32C = _crc32c_table()


def _crc32c(data: bytes) -> int:
    c = 0xFFFFFFFF
    for b in data:
        c = _CRC32C[(c ^ b) & 0xFF] ^ (c >> 8)
    return c ^ 0xFFFFFFFF


def e57_points(path: Path, n: int = 1000) -> Path:
    """A small valid E57 (one scan of ``n`` cartesian points) written by pye57."""
    import pye57

    rng = np.random.default_rng(0)
    e57 = pye57.E57(str(path), mode="w")
    e57.write_scan_raw({"cartesianX": rng.uniform(1, 5, n), "cartesianY": rng.uniform(1, 5, n),
                        "cartesianZ": rng.uniform(0, 2, n)})
    e57.close()
    return path


def e57_lying(path: Path, claimed: int = 10 ** 12, real: int = 1000) -> Path:
    """An E57 of ``real`` points whose XML says ``recordCount="claimed"``: the XML is edited in place (indentation
    taken out to keep its length) and the pages' CRC-32C checksums recomputed."""
    e57_points(path, real)
    data = bytearray(path.read_bytes())
    page, payload = 1024, 1020
    logical = bytearray()
    for p in range(0, len(data), page):
        logical += data[p:p + payload]
    xml_offset_phys, xml_len = struct.unpack("<QQ", bytes(data[24:40]))
    xml_offset = (xml_offset_phys // page) * payload + xml_offset_phys % page
    xml = bytes(logical[xml_offset:xml_offset + xml_len])
    old = f'recordCount="{real}"'.encode()
    new = f'recordCount="{claimed}"'.encode()
    assert old in xml, "pye57 wrote no recordCount attribute"
    grow = len(new) - len(old)
    edited = xml.replace(old, new, 1)
    pad = b" " * (grow + 1)
    at = edited.find(b"\n" + pad)
    assert at >= 0, "no indentation to take out"
    edited = edited[:at + 1] + edited[at + 1 + grow:]
    assert len(edited) == len(xml)
    logical[xml_offset:xml_offset + xml_len] = edited
    out = bytearray()
    for p in range(0, len(logical), payload):
        chunk = bytes(logical[p:p + payload]).ljust(payload, b"\0")
        out += chunk + struct.pack(">I", _crc32c(chunk))
    path.write_bytes(bytes(out[:len(data)]))
    return path
