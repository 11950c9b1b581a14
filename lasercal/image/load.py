"""Read 8- and 16-bit camera images and derive the 8-bit image that feature detectors work on.

Thermal images may be either (FORMATS.md, Additions): 16-bit raw counts (often centikelvin, CONVENTIONS.md "Thermal
images") or 8-bit AGC video frames (most analog and many USB thermal cameras). Both are kept as read (for radiometry
where there is any), and detection runs on :func:`to_detection_u8`: a robust percentile stretch to 0..255, optional
CLAHE and inversion. None of these steps moves a pixel: geometry (and hence corner positions) is untouched.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError
from .limits import check_decoded, check_image_file

IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".pgm", ".ppm", ".pnm", ".bmp", ".jpg", ".jpeg", ".webp", ".exr")

_EXPECT = {None: None, "u8": np.uint8, "u16": np.uint16, 8: np.uint8, 16: np.uint16}


def read_image(path, expect=None, gray: bool = True) -> np.ndarray:
    """Read an image file as stored (no bit-depth conversion).

    Parameters
    ----------
    path : image file (PNG, TIFF, PGM, ...; 8- or 16-bit)
    expect : None (8- or 16-bit), ``"u8"`` / 8 or ``"u16"`` / 16: the bit depth required
    gray : convert 3- and 4-channel images to one channel (OpenCV's BGR -> gray weights)

    Returns
    -------
    (H, W) uint8 or uint16 array ((H, W, C) with ``gray=False`` for colour files).

    Raises
    ------
    InputError naming the file: missing, unreadable or not an image, not 8/16-bit, or not of the ``expect``ed depth.
    """
    if expect not in _EXPECT:
        raise ValueError(f"expect={expect!r} but expected one of None, 'u8', 'u16', 8, 16")
    path = Path(path)
    if not path.exists():
        raise InputError("image file not found", path=str(path), fix="check the path and the shell glob")
    if path.is_dir():
        raise InputError("is a folder, expected an image file", path=str(path), fix="give the image files in it")
    check_image_file(path)   # a regular file, its header's pixel count within bounds: before any allocation
    try:
        raw = np.fromfile(str(path), dtype=np.uint8)   # imdecode, unlike imread, copes with any file name
    except OSError as e:
        raise InputError(f"cannot read file: {e.strerror}", path=str(path), fix="check permissions") from None
    # grey files, and colour files converted by the decoder (JPEG's luma directly), keeping 16-bit depth
    flags = (cv2.IMREAD_GRAYSCALE | cv2.IMREAD_ANYDEPTH) if gray else cv2.IMREAD_UNCHANGED
    img = cv2.imdecode(raw, flags) if raw.size else None
    if img is None:
        raise InputError("not a readable image (corrupt, truncated or an unsupported format)", path=str(path),
                         fix="re-export it as PNG or TIFF, or leave it out")
    check_decoded(path, img)
    if img.dtype not in (np.uint8, np.uint16):
        raise InputError(f"pixel type is {img.dtype}, expected 8- or 16-bit integers", path=str(path),
                         fix="convert it to an 8-bit or 16-bit PNG")
    if gray and img.ndim == 3:
        code = {3: cv2.COLOR_BGR2GRAY, 4: cv2.COLOR_BGRA2GRAY}.get(img.shape[2])
        img = img[:, :, 0] if code is None else cv2.cvtColor(img, code)
    want = _EXPECT[expect]
    if want is not None and img.dtype != want:
        have, need = (8 if img.dtype == np.uint8 else 16), (8 if want == np.uint8 else 16)
        fix = ("give the radiometric 16-bit files, or drop --thermal to calibrate 8-bit (e.g. palette) exports"
               if need == 16 else "give 8-bit images")
        raise InputError(f"{have}-bit image but {need}-bit is expected", path=str(path), fix=fix)
    return img


def to_detection_u8(img: np.ndarray, percentiles=(1.0, 99.0), clahe: bool = False, invert: bool = False,
                    clahe_clip: float = 2.0, clahe_tile_px: int = 40) -> np.ndarray:
    """The 8-bit image to detect features on.

    Parameters
    ----------
    img : (H, W) uint8 / uint16 / float image (raw thermal counts, temperatures or grey levels)
    percentiles : (low, high): values at or below the low percentile become 0, at or above the high one 255, linear
        in between; robust to dead pixels and a hot or cold sky corner. None keeps an 8-bit image as it is (a 16-bit
        or float one is then stretched over its full min..max).
    clahe : contrast-limited adaptive histogram equalisation after the stretch (helps low-contrast thermal boards
        under a vignetting gradient); ``clahe_clip`` is OpenCV's clip limit, ``clahe_tile_px`` the tile size, pixels
    invert : make bright dark and dark bright (hot-is-white cameras seen by detectors expecting dark features)

    Returns
    -------
    (H, W) uint8, pixel for pixel the same geometry as ``img``.
    """
    a = np.asarray(img)
    if a.ndim != 2:
        raise ValueError(f"{a.shape=} but expected (H, W); read images with gray=True")
    if percentiles is None and a.dtype == np.uint8:
        out = a.copy()
    else:
        lo_p, hi_p = (0.0, 100.0) if percentiles is None else (float(percentiles[0]), float(percentiles[1]))
        if not 0.0 <= lo_p < hi_p <= 100.0:
            raise ValueError(f"percentiles={percentiles!r} but expected 0 <= low < high <= 100")
        if a.dtype in (np.uint8, np.uint16):
            out = _stretch_integer(a, lo_p, hi_p)
        else:
            f = a.astype(np.float32)
            finite = np.isfinite(f)
            lo, hi = np.percentile(f[finite], [lo_p, hi_p]) if finite.any() else (0.0, 0.0)
            out = _stretch(f, finite, lo, hi)
    if clahe:
        h, w = out.shape
        tiles = (max(1, round(w / clahe_tile_px)), max(1, round(h / clahe_tile_px)))
        out = cv2.createCLAHE(clipLimit=float(clahe_clip), tileGridSize=tiles).apply(out)
    if invert:
        out = 255 - out
    return out


def _stretch(f: np.ndarray, finite, lo, hi) -> np.ndarray:
    """``f`` (float32) linearly from ``lo`` -> 0 to ``hi`` -> 255, clipped, rounded; non-finite values -> 0."""
    if hi <= lo:                      # a flat image: nothing to stretch
        hi = lo + 1.0
    f = np.where(finite, f, lo)
    return np.clip((f - lo) * (255.0 / (hi - lo)) + 0.5, 0, 255).astype(np.uint8)


def _stretch_integer(a: np.ndarray, lo_p: float, hi_p: float) -> np.ndarray:
    """:func:`to_detection_u8`'s stretch of an 8- or 16-bit image, the same values as ``np.percentile`` and the float
    formula give, from the image's histogram and a lookup table (a tenth of the time: no sort, one pass)."""
    levels = 256 if a.dtype == np.uint8 else 65536
    counts = np.bincount(a.ravel(), minlength=levels)
    cum = np.cumsum(counts)

    def value(rank: int) -> float:                         # the rank-th smallest pixel value
        return float(np.searchsorted(cum, rank, side="right"))

    bounds = []
    for p in (lo_p, hi_p):                       # numpy's "linear" percentile of the sorted values, to the last bit
        pos = (a.size - 1) * (p / 100.0)
        k = min(int(np.floor(pos)), a.size - 1)
        v0, v1 = value(k), value(min(k + 1, a.size - 1))
        t = pos - k
        bounds.append(np.float64(v0 + (v1 - v0) * t if t < 0.5 else v1 - (v1 - v0) * (1 - t)))
    lut = _stretch(np.arange(levels, dtype=np.float32), True, bounds[0], bounds[1])
    return lut[a]
