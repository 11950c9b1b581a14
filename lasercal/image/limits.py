"""Image files checked before they are decoded: regular files only, pixel counts from the header within bounds.

A 0.4 MB PNG can declare 20000 x 20000 pixels (879 MB once decoded), a 200-byte TIFF an 800 MB strip, a path a
named pipe (reading it blocks for ever). :func:`check_image_file` reads the header of PNG, JPEG, TIFF, BMP and
PNM files (the formats lasercal's cameras write) and refuses, before OpenCV allocates anything:

- an image of more than :data:`MAX_IMAGE_PIXELS` pixels or smaller than :data:`MIN_IMAGE_SIDE_PX` on a side;
- an uncompressed TIFF whose pixels, or any TIFF whose strips or tiles, need more bytes than the file has.

Other formats (WebP, EXR) are left to OpenCV's own limit. :func:`check_decoded` repeats the size bounds on the
decoded array (formats without a header parsed here).
"""

from __future__ import annotations

import struct
from ..errors import InputError

MAX_IMAGE_PIXELS = 120_000_000
"""Largest image read (pixels): above the largest camera sensors (100 MP medium format, 11648 x 8736); a 16-bit
image of this size is 240 MB decoded."""
MIN_IMAGE_SIDE_PX = 16
"""Smallest image side (px): fewer pixels cannot show a target or a board (OpenCV's board detectors assert on
them); the smallest thermal arrays in use are 32 x 24."""
IMAGE_MAX_BYTES = 2 << 30
"""Largest image file read (bytes)."""
HEADER_BYTES = 1 << 16
"""Bytes read to find the dimensions (a JPEG's frame header follows its EXIF and thumbnails)."""


def check_image_file(path) -> tuple[int, int] | None:
    """Check an image file before decoding it; returns ``(width, height)`` from its header when the format is one
    parsed here, else None. Raises InputError naming the file (not a regular file, too many or too few pixels, a
    TIFF claiming more data than the file has)."""
    from ..model.files import check_regular

    st = check_regular(path, "image", IMAGE_MAX_BYTES)
    with open(path, "rb") as fh:
        head = fh.read(HEADER_BYTES)
    size = _dimensions(path, head, st.st_size)
    if size is not None:
        _check_size(path, *size)
    return size


def check_decoded(path, img) -> None:
    """The size bounds on a decoded image (H, W[, C])."""
    h, w = img.shape[:2]
    _check_size(path, int(w), int(h))


def _check_size(path, width: int, height: int) -> None:
    if width * height > MAX_IMAGE_PIXELS:
        raise InputError(f"the image is {width} x {height} px ({width * height / 1e6:.0f} MP), more than the "
                         f"{MAX_IMAGE_PIXELS / 1e6:.0f} MP of any camera lasercal calibrates", path=str(path),
                         fix="give the camera's own image (or check that the header is not damaged)")
    if min(width, height) < MIN_IMAGE_SIDE_PX:
        raise InputError(f"the image is {width} x {height} px, smaller than {MIN_IMAGE_SIDE_PX} px on a side: it "
                         f"cannot show a target or a board", path=str(path), fix="give the camera's own image")


def _dimensions(path, head: bytes, file_size: int) -> tuple[int, int] | None:
    if head.startswith(b"\x89PNG\r\n\x1a\n") and len(head) >= 24 and head[12:16] == b"IHDR":
        return struct.unpack(">II", head[16:24])
    if head[:2] == b"\xff\xd8":
        return _jpeg(head)
    if head[:4] in (b"II*\x00", b"MM\x00*"):
        return _tiff(path, file_size)
    if head[:2] == b"BM" and len(head) >= 26:
        w, h = struct.unpack("<ii", head[18:26])
        return abs(w), abs(h)
    if head[:1] == b"P" and head[1:2] in b"123456" and len(head) > 2:
        return _pnm(head)
    return None


def _jpeg(head: bytes) -> tuple[int, int] | None:
    i = 2
    while i + 9 < len(head):
        if head[i] != 0xFF:
            i += 1
            continue
        marker = head[i + 1]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7 or marker == 0xFF:
            i += 1 if marker == 0xFF else 2
            continue
        length = struct.unpack(">H", head[i + 2:i + 4])[0]
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            h, w = struct.unpack(">HH", head[i + 5:i + 9])
            return w, h
        i += 2 + length
    return None


def _pnm(head: bytes) -> tuple[int, int] | None:
    tokens = []
    for line in head[2:].split(b"\n"):
        line = line.split(b"#", 1)[0]
        tokens += line.split()
        if len(tokens) >= 2:
            try:
                return int(tokens[0]), int(tokens[1])
            except ValueError:
                return None
    return None


_TIFF_TYPES = {1: 1, 3: 2, 4: 4, 16: 8}  # BYTE, SHORT, LONG, LONG8


def _tiff(path, file_size: int) -> tuple[int, int] | None:
    """(width, height) of the first image of a TIFF; checks its strips / tiles and uncompressed size against the
    file."""
    with open(path, "rb") as fh:
        data = fh.read(min(file_size, 1 << 22))
    endian = "<" if data[:2] == b"II" else ">"
    try:
        (offset,) = struct.unpack(endian + "I", data[4:8])
        (n,) = struct.unpack(endian + "H", data[offset:offset + 2])
        tags = {}
        for k in range(min(n, 512)):
            e = offset + 2 + 12 * k
            tag, typ, count = struct.unpack(endian + "HHI", data[e:e + 8])
            width = _TIFF_TYPES.get(typ)
            if width is None:
                continue
            if width * count <= 4:
                raw = data[e + 8:e + 8 + width * count]
            else:
                (ptr,) = struct.unpack(endian + "I", data[e + 8:e + 12])
                raw = data[ptr:ptr + width * min(count, 1 << 16)]
            fmt = {1: "B", 2: "H", 4: "I", 8: "Q"}[width]
            tags[tag] = list(struct.unpack(endian + fmt * (len(raw) // width), raw))
    except (struct.error, IndexError):
        return None  # OpenCV reports a damaged file itself
    if 256 not in tags or 257 not in tags:
        return None
    w, h = tags[256][0], tags[257][0]
    _check_size(path, w, h)
    counts = tags.get(279) or tags.get(325) or []  # StripByteCounts, TileByteCounts
    if sum(counts) > file_size:
        raise InputError(f"the TIFF's strips claim {sum(counts) / 1e6:.1f} MB but the file has "
                         f"{file_size / 1e6:.3f} MB", path=str(path),
                         fix="the file is truncated or its header is wrong: export the image again")
    bits = sum(tags.get(258, [1])) or 1
    spp = tags.get(277, [1])[0] or 1
    bits = bits if len(tags.get(258, [])) > 1 else bits * spp
    if tags.get(259, [1])[0] == 1 and w * h * bits / 8 > file_size:
        raise InputError(f"the uncompressed TIFF claims {w} x {h} px ({w * h * bits / 8e6:.1f} MB) but the file has "
                         f"{file_size / 1e6:.3f} MB", path=str(path),
                         fix="the file is truncated or its header is wrong: export the image again")
    return w, h

