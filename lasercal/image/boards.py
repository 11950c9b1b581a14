"""Calibration boards: the ``--board`` spec, their object points, and their detection in 8-bit images.

Board specs (sizes in metres):

- ``chessboard:COLSxROWS:SQUARE_M[:DICT]`` — COLSxROWS are *inner corners* per row and column, OpenCV's
  ``patternSize`` (a board of 10 x 7 squares is ``9x6``). DICT names the ArUco dictionary of a marker printed over
  the board's centre (its centre on the board's centre, its x axis along the rows): partial views are then labelled
  on the board (needed for stereo), not only consistently within the view.
- ``circles:COLSxROWS:SPACING_M`` — symmetric grid of COLS circles per row, ROWS rows, centre spacing.
- ``acircles:COLSxROWS:SPACING_M`` — OpenCV's asymmetric grid (``4x11`` for the OpenCV sample): point (i, j) at
  ``((2 i + j % 2) * SPACING_M, j * SPACING_M)``.
- ``charuco:COLSxROWS:SQUARE_M:MARKER_M[:DICT]`` — COLSxROWS are *squares* (OpenCV's CharucoBoard size), DICT an
  OpenCV ArUco dictionary name (default ``DICT_5X5_100``); the interior corners are the points.

Object points are in the board frame: z = 0 on the board surface, x along a row, y along a column, metres, in
OpenCV's point order. Image points are pixels, centre of the top-left pixel at (0, 0).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, replace

import cv2
import numpy as np

from ..errors import InputError

KINDS = ("chessboard", "circles", "acircles", "charuco")
_SPEC_HELP = ("use chessboard:COLSxROWS:SQUARE_M[:DICT] (inner corners, e.g. chessboard:9x6:0.05), "
              "circles:COLSxROWS:SPACING_M, acircles:COLSxROWS:SPACING_M (circles may add :DIAMETER_M) or "
              "charuco:COLSxROWS:SQUARE_M:MARKER_M[:DICT]")


@dataclass(frozen=True)
class BoardSpec:
    """A planar calibration board.

    kind : "chessboard" | "circles" | "acircles" | "charuco"
    cols, rows : points per row and rows (chessboard: inner corners; charuco: squares)
    pitch_m : square side (chessboard, charuco) or circle spacing (circles, acircles), metres
    marker_m : ArUco marker side (charuco only), metres
    dictionary : ArUco dictionary name (charuco only)
    diameter_m : circle diameter (circles, acircles; optional, used to correct the perspective bias of blob centres)
    centre_marker : chessboard only: ArUco dictionary name of a marker printed over the board's centre, or ""
    """

    kind: str
    cols: int
    rows: int
    pitch_m: float
    marker_m: float = 0.0
    dictionary: str = "DICT_5X5_100"
    diameter_m: float = 0.0
    centre_marker: str = ""

    @property
    def pattern_size(self) -> tuple[int, int]:
        """OpenCV's patternSize (points per row, points per column)."""
        return (self.cols, self.rows)

    @property
    def n_points(self) -> int:
        if self.kind == "charuco":
            return (self.cols - 1) * (self.rows - 1)
        return self.cols * self.rows

    @property
    def is_circles(self) -> bool:
        return self.kind in ("circles", "acircles")

    def object_points(self) -> np.ndarray:
        """(n_points, 3) float64 board-frame points in OpenCV's detection order, metres."""
        p = self.pitch_m
        if self.kind in ("chessboard", "circles"):
            j, i = np.mgrid[0:self.rows, 0:self.cols]
            xy = np.column_stack([i.ravel() * p, j.ravel() * p])
        elif self.kind == "acircles":
            j, i = np.mgrid[0:self.rows, 0:self.cols]
            xy = np.column_stack([(2 * i.ravel() + j.ravel() % 2) * p, j.ravel() * p])
        else:  # charuco interior corner k (OpenCV's id) at ((k % (cols-1) + 1) p, (k // (cols-1) + 1) p), in float64
            k = np.arange((self.cols - 1) * (self.rows - 1))
            xy = np.column_stack([(k % (self.cols - 1) + 1) * p, (k // (self.cols - 1) + 1) * p])
        return np.column_stack([xy, np.zeros(len(xy))]).astype(np.float64)

    def charuco_board(self):
        """The ``cv2.aruco.CharucoBoard`` of a charuco spec."""
        aruco = _aruco()
        dictionary = aruco.getPredefinedDictionary(getattr(aruco, self.dictionary))
        return aruco.CharucoBoard((self.cols, self.rows), self.pitch_m, self.marker_m, dictionary)

    def __str__(self) -> str:
        extra = f":{self.marker_m:g}:{self.dictionary}" if self.kind == "charuco" else ""
        if self.centre_marker:
            extra = f":{self.centre_marker}"
        return f"{self.kind}:{self.cols}x{self.rows}:{self.pitch_m:g}{extra}"


def parse_board(spec: str, key: str = "--board") -> BoardSpec:
    """Parse a board spec string (see the module docstring). Raises :class:`InputError` naming the bad part."""
    text = str(spec).strip()
    parts = text.split(":")
    kind = parts[0].lower()
    if kind not in KINDS:
        raise InputError(f"unknown board kind {parts[0]!r} in {text!r}", key=key, fix=_SPEC_HELP)
    # fields after the kind: size, then numbers (pitch; charuco: square, marker; circles: spacing[, diameter])
    n_min, n_max = {"chessboard": (2, 3), "circles": (2, 3), "acircles": (2, 3), "charuco": (3, 4)}[kind]
    if not n_min <= len(parts) - 1 <= n_max:
        raise InputError(f"{text!r} has {len(parts) - 1} fields after '{kind}:'", key=key, fix=_SPEC_HELP)
    m = re.fullmatch(r"(\d+)[xX](\d+)", parts[1])
    if not m:
        raise InputError(f"{parts[1]!r} is not COLSxROWS (two integers, e.g. 9x6) in {text!r}", key=key,
                         fix=_SPEC_HELP)
    cols, rows = int(m.group(1)), int(m.group(2))
    if cols < 2 or rows < 2 or (kind == "charuco" and min(cols, rows) < 3):
        raise InputError(f"board {cols}x{rows} is too small in {text!r}", key=key,
                         fix="give at least 2 points per row and column (3x3 squares for charuco)")
    numbers = parts[2:4] if kind == "charuco" else parts[2:3] if kind == "chessboard" else parts[2:]
    sizes = []
    for s in numbers:
        try:
            v = float(s)
        except ValueError:
            raise InputError(f"size {s!r} is not a number in {text!r}", key=key,
                             fix="give sizes in metres, e.g. 0.05 for a 50 mm square") from None
        if not np.isfinite(v) or v <= 0:
            raise InputError(f"size {s!r} must be positive in {text!r}", key=key, fix="give sizes in metres")
        if v > 2.0:
            raise InputError(f"size {v:g} m is implausible for a board in {text!r}", key=key,
                             fix="sizes are in metres: 50 mm is 0.05")
        sizes.append(v)
    if kind == "chessboard":
        marker = _dictionary_name(parts[3], text, key) if len(parts) > 3 else ""
        return BoardSpec(kind, cols, rows, sizes[0], centre_marker=marker)
    if kind != "charuco":
        diameter = sizes[1] if len(sizes) > 1 else 0.0
        if diameter and diameter >= sizes[0] * (2 if kind == "acircles" else 1):
            raise InputError(f"circle diameter {diameter:g} m does not fit the spacing {sizes[0]:g} m in {text!r}",
                             key=key, fix="circles:COLSxROWS:SPACING_M[:DIAMETER_M]")
        return BoardSpec(kind, cols, rows, sizes[0], diameter_m=diameter)
    dictionary = _dictionary_name(parts[4], text, key) if len(parts) > 4 else "DICT_5X5_100"
    if sizes[1] >= sizes[0]:
        raise InputError(f"marker {sizes[1]:g} m must be smaller than the square {sizes[0]:g} m in {text!r}", key=key,
                         fix="charuco:COLSxROWS:SQUARE_M:MARKER_M, e.g. charuco:8x6:0.04:0.03")
    return BoardSpec(kind, cols, rows, sizes[0], marker_m=sizes[1], dictionary=dictionary)


def _dictionary_name(name: str, text: str, key: str) -> str:
    dictionary = name.upper()
    aruco = _aruco()
    if not dictionary.startswith("DICT_") or not hasattr(aruco, dictionary):
        names = ", ".join(n for n in dir(aruco) if n.startswith("DICT_") and n.upper() == n)
        raise InputError(f"unknown ArUco dictionary {name!r} in {text!r}", key=key, fix=f"use one of {names}")
    return dictionary


def _aruco():
    aruco = getattr(cv2, "aruco", None)
    if aruco is None or not hasattr(aruco, "CharucoDetector"):
        raise InputError(f"this OpenCV ({cv2.__version__}) has no cv2.aruco.CharucoDetector", key="--board",
                         fix="install opencv-python(-headless) >= 4.7, or use a chessboard or circle grid")
    return aruco


# --- detection ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Detection:
    """Board points found in one image.

    image_points : (N, 2) float64 pixels
    object_points : (N, 3) float64 board-frame points, metres (same order)
    method : which detector found them (e.g. "findChessboardCornersSB+saddle fit")
    point_ids : (N,) int indices into ``board.object_points()`` when the points are the board's own (a whole board,
        a ChArUco board, or a partial chessboard fixed by its marker); None when the labels are consistent within
        this view only (a partial chessboard: its own origin; fine for intrinsics, not for stereo)
    fit_rms_px : chessboards: RMS residual of the board's smooth image fit (a bound on the view's corner noise), px;
        NaN when not measured
    """

    image_points: np.ndarray
    object_points: np.ndarray
    method: str
    point_ids: np.ndarray | None = None
    fit_rms_px: float = float("nan")


@dataclass(frozen=True)
class BoardSearch:
    """What a search for the board in one image gave: ``detection`` or None, and ``reason`` when None ("board not
    found", or why the corners found were rejected)."""

    detection: Detection | None
    reason: str = ""


@dataclass(frozen=True)
class DetectOptions:
    """Detector settings.

    chessboard_method : "auto" (OpenCV's finders, then X-junctions for partial boards), "opencv" (OpenCV's finders
        only: whole boards), "xcorners" (X-junctions only)
    blob_color : circles: 0 dark circles on light, 255 light (hot) circles on dark, None tries both
    min_blob_area_px : smallest circle area accepted, pixels (low for 320 x 240 thermal)
    upscale_below_px : circle grids and ChArUco in images narrower than this are also searched at 2x and 3x
    sector_first : chessboards: try ``findChessboardCornersSB`` before the classic ``findChessboardCorners`` (thermal
        frames: on the 47 real LWIR views of thermal_board_czha626 the classic detector finds 3 and takes ~1.5x the
        sector detector's time to fail on the others)
    """

    chessboard_method: str = "auto"
    blob_color: int | None = None
    min_blob_area_px: float = 8.0
    upscale_below_px: int = 800
    sector_first: bool = False


def detect_board(gray_u8: np.ndarray, board: BoardSpec, options: DetectOptions | None = None,
                 refine_u8: np.ndarray | None = None, use_sb: bool = True, partial: bool = True) -> BoardSearch:
    """Find ``board`` in an 8-bit image (see :func:`lasercal.image.load.to_detection_u8`).

    Chessboards: :func:`lasercal.image.chessboard.find_chessboard` (OpenCV's finders, then X-junctions for partial
    views when ``partial``; refined and checked there), on ``refine_u8`` for the sub-pixel step (default: the
    detection image; give a plain percentile stretch when detecting on a CLAHE image: CLAHE's local tone mapping
    moves corners). ``use_sb`` False skips ``findChessboardCornersSB``. Circles: ``findCirclesGrid`` with a
    :class:`cv2.SimpleBlobDetector` looking for dark or light blobs, checked by :func:`grid_consistent`. ChArUco:
    ``cv2.aruco.CharucoDetector``. Small images (< ``options.upscale_below_px`` wide) are also searched at 2x and
    3x for circle grids and ChArUco boards.
    """
    from .chessboard import find_chessboard

    options = options or DetectOptions()
    img = np.asarray(gray_u8)
    if img.dtype != np.uint8 or img.ndim != 2:
        raise ValueError(f"{img.dtype=}, {img.shape=} but expected (H, W) uint8; use to_detection_u8")
    refine = img if refine_u8 is None else np.asarray(refine_u8)
    if refine.shape != img.shape:
        raise ValueError(f"{refine.shape=} but the detection image is {img.shape}")
    if board.kind == "chessboard":
        method = options.chessboard_method
        if method not in ("auto", "opencv", "xcorners"):
            raise ValueError(f"chessboard_method={method!r} but expected 'auto', 'opencv' or 'xcorners'")
        found = find_chessboard(img, board, refine, use_opencv=method != "xcorners", use_sb=use_sb,
                                use_xcorners=partial and method != "opencv", sector_first=options.sector_first)
        if not found.found:
            return BoardSearch(None, found.reason)
        obj = np.column_stack([found.ij * board.pitch_m, np.zeros(len(found.ij))]).astype(np.float64)
        ids = (found.ij[:, 1] * board.cols + found.ij[:, 0]).astype(np.int64) if found.absolute else None
        return BoardSearch(Detection(found.uv, obj, f"{found.method}+{found.refinement}", ids, found.fit_rms_px))
    scales = (1, 2, 3) if img.shape[1] < options.upscale_below_px else (1,)
    for scale in scales:
        big = img if scale == 1 else cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_CUBIC)
        found = _find_circles(big, board, options) if board.is_circles else _find_charuco(big, board)
        if found is None:
            continue
        uv, obj, ids, method = found
        if scale != 1:   # pixel centres: u_big = scale * (u + 1/2) - 1/2
            uv = (uv + 0.5) / scale - 0.5
            method += f" at {scale}x"
        if board.kind == "charuco":
            uv = _refine_points(refine, uv)
        elif not grid_consistent(uv, obj):
            continue          # a blob centre on the wrong feature: try the next scale
        return BoardSearch(Detection(uv, obj, method, ids))
    return BoardSearch(None, "board not found")


def grid_consistent(uv: np.ndarray, object_points: np.ndarray) -> bool:
    """False when some point of a full grid is off the smooth image of the board.

    A cubic polynomial from board to image coordinates absorbs perspective and lens distortion over one board
    (residuals <= 0.25 px on rendered thermal and visible boards); a point on the wrong feature is off by pixels.
    Threshold: max(1 px, 8 x median residual).
    """
    xy = np.asarray(object_points, dtype=np.float64)[:, :2]
    span = np.ptp(xy, axis=0)
    if np.any(span <= 0) or len(xy) < 16:
        return True
    x, y = (2 * (xy - xy.min(axis=0)) / span - 1).T
    A = np.column_stack([x ** a * y ** b for a in range(4) for b in range(4) if a + b <= 3])
    coef, *_ = np.linalg.lstsq(A, uv, rcond=None)
    r = np.linalg.norm(uv - A @ coef, axis=1)
    return bool(r.max() <= max(1.0, 8.0 * float(np.median(r))))


def _refine_points(img, uv, win: int = 3) -> np.ndarray:
    c = np.asarray(uv, dtype=np.float32).reshape(-1, 1, 2)
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-3)
    return cv2.cornerSubPix(img, c, (win, win), (-1, -1), criteria).reshape(-1, 2).astype(np.float64)


def blob_detector(blob_color: int, min_area_px: float = 8.0, max_area_px: float = 1e6):
    """A SimpleBlobDetector for circle-grid dots: ``blob_color`` 0 finds dark dots, 255 light (hot) ones."""
    p = cv2.SimpleBlobDetector_Params()
    p.filterByColor = True
    p.blobColor = int(blob_color)
    p.filterByArea = True
    p.minArea = float(min_area_px)
    p.maxArea = float(max_area_px)
    p.filterByCircularity = False
    p.filterByConvexity = True
    p.minConvexity = 0.8
    p.filterByInertia = True
    p.minInertiaRatio = 0.1          # circles seen at up to ~80 deg incidence
    p.minThreshold, p.maxThreshold, p.thresholdStep = 20.0, 235.0, 10.0
    p.minRepeatability = 2
    p.minDistBetweenBlobs = 2.0
    return cv2.SimpleBlobDetector.create(p)


def _find_circles(img, board, options):
    flags = cv2.CALIB_CB_ASYMMETRIC_GRID if board.kind == "acircles" else cv2.CALIB_CB_SYMMETRIC_GRID
    h, w = img.shape
    colors = (0, 255) if options.blob_color is None else (int(options.blob_color),)
    obj = board.object_points()
    for color in colors:
        detector = blob_detector(color, options.min_blob_area_px, max_area_px=0.25 * h * w)
        for extra in (0, cv2.CALIB_CB_CLUSTERING):
            ok, centers = cv2.findCirclesGrid(img, board.pattern_size, flags=flags | extra, blobDetector=detector)
            if ok and centers is not None and len(centers) == len(obj):
                name = f"findCirclesGrid({'light' if color == 255 else 'dark'} blobs)"
                return centers.reshape(-1, 2).astype(np.float64), obj, np.arange(len(obj)), name
    return None


def _find_charuco(img, board):
    aruco = _aruco()
    cb = board.charuco_board()
    detector = aruco.CharucoDetector(cb)
    corners, ids, _, _ = detector.detectBoard(img)
    if corners is None or ids is None or len(ids) < 6:
        return None
    ids = ids.ravel().astype(np.int64)
    if cb.checkCharucoCornersCollinear(ids.reshape(-1, 1).astype(np.int32)):
        return None
    obj = board.object_points()[ids]
    return corners.reshape(-1, 2).astype(np.float64), obj, ids, "CharucoDetector"


def find_board(image: np.ndarray, board: BoardSpec, *, percentiles=(1.0, 99.0), invert: bool = False,
               clahe: bool = False, options: DetectOptions | None = None,
               try_variants: bool = False) -> Detection | None:
    """:func:`search_board`'s detection (None when not found or rejected)."""
    return search_board(image, board, percentiles=percentiles, invert=invert, clahe=clahe, options=options,
                        try_variants=try_variants).detection


def search_board(image: np.ndarray, board: BoardSpec, *, percentiles=(1.0, 99.0), invert: bool = False,
                 clahe: bool = False, options: DetectOptions | None = None,
                 try_variants: bool = False) -> BoardSearch:
    """Find ``board`` in a raw image (8- or 16-bit, (H, W)): preprocess with
    :func:`lasercal.image.load.to_detection_u8` and :func:`detect_board`.

    With ``try_variants`` (the thermal detection aids; default off), a board that OpenCV's finders miss with the
    given ``invert`` / ``clahe`` is searched again with CLAHE
    and with the opposite polarity: a heated board with cold (low-emissivity) squares on a cold border needs the
    inversion that gives OpenCV's detectors their light border, and a low-contrast board under vignetting needs
    CLAHE. Partial views (X-junctions, which see either polarity) are then searched once, on the plain stretch.
    Without variants, on the plain stretch, the search is :func:`lasercal.image.chessboard.find_chessboard`'s in one
    pass (classic finder, X-junctions, the sector finder only when the X-junction grid may be the whole board).
    Corners are always refined on the plain stretch (no CLAHE). Returns a :class:`BoardSearch` (``method`` names
    the variant).
    """
    from .load import to_detection_u8

    options = options or DetectOptions()
    img = np.asarray(image)
    refine = to_detection_u8(img, percentiles=percentiles)
    variants = [(invert, clahe)]
    if try_variants:
        variants += [(invert, True), (not invert, clahe), (not invert, True)]
    chessboard = board.kind == "chessboard"
    tried = []
    reason = ""
    for inv, cl in variants:
        if (inv, cl) in tried:
            continue
        tried.append((inv, cl))
        gray = refine if not (cl or inv) else to_detection_u8(refine, percentiles=None, clahe=cl, invert=inv)
        if chessboard and options.chessboard_method == "xcorners":
            break
        # one variant, the plain stretch: the chessboard search in its own order (X-junctions before the sector
        # finder, which they can spare); otherwise OpenCV's finders over the variants, X-junctions last
        single = chessboard and options.chessboard_method == "auto" and not try_variants and gray is refine
        opts = replace(options, chessboard_method="opencv") if chessboard and options.chessboard_method == "auto" \
            and not single else options
        found = detect_board(gray, board, opts, refine_u8=refine, use_sb=len(tried) == 1)   # SB: first variant
        if found.detection is not None:
            tags = [t for t, on in (("inverted", inv), ("CLAHE", cl)) if on]
            det = found.detection
            method = det.method + (f" ({', '.join(tags)})" if tags else "")
            return BoardSearch(replace(det, method=method))
        if single:
            return BoardSearch(None, found.reason or "board not found")
        if found.reason != "board not found":
            reason = reason or found.reason
    if chessboard and options.chessboard_method in ("auto", "xcorners"):
        found = detect_board(refine, board, replace(options, chessboard_method="xcorners"), refine_u8=refine)
        if found.detection is not None:
            return found
        if found.reason != "board not found":
            reason = reason or found.reason
    return BoardSearch(None, reason or "board not found")
