"""Board images to calibrated intrinsics: read, detect on both cores, calibrate, check plausibility.

This is the job behind ``lasercal intrinsics`` (the command only parses arguments and prints): :func:`find_views`
reads every image (8- or 16-bit; thermal frames of either depth, ``DetectionAids`` only choose the preprocessing),
searches the board in it (:func:`lasercal.image.boards.search_board`) in a pool of threads -- OpenCV's finders,
filters and refinements release the GIL, so the views are detected on every core -- and reports progress through a
callback. :func:`calibrate_views` then solves (:func:`lasercal.image.intrinsics.calibrate`) and checks the result
(:func:`lasercal.image.plausibility.check_plausibility`). Nothing here prints or parses arguments; bad files are
:class:`~lasercal.errors.InputError` naming the file.
"""

from __future__ import annotations

import os
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np

from ..errors import InputError
from .boards import BoardSpec, DetectOptions, Detection, search_board
from .intrinsics import BoardView, IntrinsicsOptions, IntrinsicsResult, calibrate
from .load import IMAGE_SUFFIXES, read_image
from .plausibility import Plausibility, check_plausibility


@dataclass(frozen=True)
class DetectionAids:
    """How images are prepared for detection (none of it moves a pixel).

    thermal : thermal frames (8-bit AGC video or 16-bit counts): stretch every frame, try OpenCV's sector-based
        finder before the classic one, and retry OpenCV's finders on the inverted and CLAHE images when the plain one
        fails
    invert : invert the detection image (hot features -> dark)
    clahe : local contrast equalisation before OpenCV's finders (corners are refined on the plain stretch)
    percentiles : (low, high) of the detection stretch for 16-bit and thermal frames
    blob_color : circle grids: 0 dark, 255 light circles, None both
    partial : search partial chessboards (X-junctions) when OpenCV's finders see no whole board
    """

    thermal: bool = False
    invert: bool = False
    clahe: bool = False
    percentiles: tuple[float, float] = (1.0, 99.0)
    blob_color: int | None = None
    partial: bool = True


@dataclass(frozen=True)
class ViewFind:
    """One image: path, size (width, height), the board view for the solver, the detection (None when not found)
    and the reason when not, seconds spent."""

    path: Path
    size: tuple[int, int]
    view: BoardView
    detection: Detection | None
    reason: str
    seconds: float


@dataclass(frozen=True)
class IntrinsicsRun:
    """A calibration from images: the per-image finds, the solver's result, its plausibility, detection seconds
    (wall), the image size, and the number of detection workers used."""

    finds: tuple
    result: IntrinsicsResult
    plausibility: Plausibility
    detect_seconds: float
    image_size: tuple[int, int]
    jobs: int


Progress = Callable[[int, int, str], None]
"""``progress(done, total, name)`` after each image."""


def expand_image_paths(items: Sequence) -> list[Path]:
    """Files as given; folders -> their image files, sorted. Missing paths are errors naming them; duplicates (the
    same file twice) are dropped."""
    out = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            files = sorted(f for f in p.iterdir() if f.is_file() and f.suffix.lower() in IMAGE_SUFFIXES)
            if not files:
                raise InputError("folder holds no images", path=str(p),
                                 fix=f"give image files ({', '.join(IMAGE_SUFFIXES)})")
            out.extend(files)
        elif not p.exists():
            raise InputError("image file not found", path=str(p), fix="check the path and the shell glob")
        else:
            out.append(p)
    seen, unique = set(), []
    for p in out:
        key = p.resolve()
        if key not in seen:
            seen.add(key)
            unique.append(p)
    return unique


def find_views(paths: Sequence, board: BoardSpec, aids: DetectionAids | None = None, *, jobs: int = 0,
               progress: Progress | None = None) -> list[ViewFind]:
    """Read and search every image (``jobs`` threads, 0: one per CPU), in input order. Raises the first read error
    (in input order, so the file reported is the first bad one)."""
    aids = aids or DetectionAids()
    options = DetectOptions(blob_color=aids.blob_color, chessboard_method="auto" if aids.partial else "opencv",
                            sector_first=aids.thermal)
    paths = [Path(p) for p in paths]

    def one(path: Path) -> ViewFind:
        t0 = time.perf_counter()
        img = read_image(path)
        stretch = tuple(aids.percentiles) if (img.dtype != np.uint8 or aids.thermal) else None
        found = search_board(img, board, percentiles=stretch, invert=aids.invert, clahe=aids.clahe, options=options,
                             try_variants=aids.thermal)
        det = found.detection
        name = str(path)
        if det is None:
            view = BoardView(name, reason=found.reason)
        else:
            view = BoardView(name, det.image_points, det.object_points, det.method, det.fit_rms_px,
                             board_labels=det.point_ids is not None or board.kind != "chessboard")
        return ViewFind(path, (img.shape[1], img.shape[0]), view, det, found.reason, time.perf_counter() - t0)

    jobs = jobs or default_jobs()
    previous = cv2.getNumThreads()
    cv2.setNumThreads(1 if jobs > 1 else previous)   # one OpenCV thread per worker: the workers fill the cores
    try:
        with _single_thread_blas():
            return _each_image(one, paths, jobs, progress)
    finally:
        cv2.setNumThreads(previous)


def _single_thread_blas():
    """One BLAS thread during detection: its products are of a few thousand ring samples, where threads only add
    synchronisation; on the loaded 2-core machine, BLAS threads made the X-junction ring test 5x slower (1.04 s
    against 0.18 s on the rendered partial views of tools/bench_intrinsics.py, measured with cProfile)."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover  (a dependency; without it detection is right, only slower)
        import contextlib

        return contextlib.nullcontext()
    return threadpool_limits(1, user_api="blas")


def _each_image(one, paths: list, jobs: int, progress: Progress | None) -> list:
    """``one(path)`` for every path, on ``jobs`` threads, in input order; the first error in input order is raised."""
    done = 0
    results: list = [None] * len(paths)
    if jobs <= 1 or len(paths) < 2:
        for k, p in enumerate(paths):
            results[k] = one(p)
            done += 1
            if progress:
                progress(done, len(paths), p.name)
    else:
        with ThreadPoolExecutor(max_workers=jobs) as pool:
            futures = {pool.submit(one, p): k for k, p in enumerate(paths)}
            errors = {}
            for fut in _as_completed(futures):
                k = futures[fut]
                try:
                    results[k] = fut.result()
                except Exception as exc:          # re-raised below in input order
                    errors[k] = exc
                done += 1
                if progress:
                    progress(done, len(paths), paths[k].name)
            if errors:
                raise errors[min(errors)]
    return [r for r in results if r is not None]


def common_size(finds: Sequence[ViewFind]) -> tuple[int, int]:
    """The size shared by all images; an error names the files whose size differs from the majority."""
    sizes = Counter(f.size for f in finds)
    (w, h), n = sizes.most_common(1)[0]
    odd = [f for f in finds if f.size != (w, h)]
    if odd:
        first = odd[0]
        others = f" and {len(odd) - 1} more" if len(odd) > 1 else ""
        raise InputError(f"image is {first.size[0]}x{first.size[1]} but {n} of the {len(finds)} images are "
                         f"{w}x{h}{others}", path=str(first.path),
                         fix="calibrate one camera (one image size) per run; remove the odd file(s)")
    return (w, h)


def calibrate_images(paths: Sequence, board: BoardSpec, *, aids: DetectionAids | None = None,
                     options: IntrinsicsOptions | None = None, name: str = "camera", modality: str = "visible",
                     nominal=None, nominal_hfov_deg: float | None = None, jobs: int = 0,
                     progress: Progress | None = None) -> IntrinsicsRun:
    """Find the board in ``paths``, calibrate, check plausibility (see the module docstring).

    Raises :class:`InputError` when the board is found in no image (the message names the images and the likely
    fix), or when the images differ in size.
    """
    t0 = time.perf_counter()
    finds = find_views(paths, board, aids, jobs=jobs, progress=progress)
    t_detect = time.perf_counter() - t0
    size = common_size(finds)
    if not any(f.detection is not None for f in finds):
        reasons = Counter(f.reason for f in finds)
        raise InputError(f"board {board} not found in any of the {len(finds)} images ({_names(finds)}); "
                         + "; ".join(f"{r} ({n} image{'s' if n > 1 else ''})" for r, n in reasons.most_common(3)),
                         fix=not_found_fix(board, aids or DetectionAids()))
    result = calibrate([f.view for f in finds], board, size, options, name=name)
    plaus = check_plausibility(result, modality, nominal=nominal, nominal_hfov_deg=nominal_hfov_deg)
    return IntrinsicsRun(tuple(finds), result, plaus, t_detect, size, jobs or default_jobs())


def default_jobs() -> int:
    """Detection workers: one per CPU (at most 8)."""
    return max(1, min(8, os.cpu_count() or 1))


def not_found_fix(board: BoardSpec, aids: DetectionAids) -> str:
    """What to try when the board is found nowhere."""
    if board.kind == "chessboard":
        hint = (f"check COLSxROWS: chessboard counts inner corners ({board.cols}x{board.rows} means "
                f"{board.cols + 1}x{board.rows + 1} squares)")
    elif board.kind == "charuco":
        hint = "check COLSxROWS (squares), the marker size and the dictionary (:DICT_...)"
    else:
        hint = "check COLSxROWS (circles per row x rows) and circles vs acircles; try --blobs light or dark"
    if aids.thermal or aids.invert:
        hint += "; try " + " / ".join(x for x, on in (("--invert", not aids.invert), ("--clahe", not aids.clahe),
                                                       ("no --invert", aids.invert)) if on)
    else:
        hint += "; for thermal images add --thermal (it also tries --invert and --clahe)"
    return hint


def _names(finds, n: int = 4) -> str:
    shown = ", ".join(str(f.path) for f in finds[:n])
    return shown + (f", ... {len(finds) - n} more" if len(finds) > n else "")


def _as_completed(futures):
    from concurrent.futures import as_completed

    return as_completed(futures)


# --- stereo pairs ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StereoRun:
    """A stereo calibration from image pairs: each side's finds, the :class:`~lasercal.image.stereo.StereoResult`,
    each camera's plausibility and the pair's (stereo RMS, baseline against the nominal), detection seconds."""

    left_finds: tuple
    right_finds: tuple
    result: object
    plausibility_left: Plausibility
    plausibility_right: Plausibility
    plausibility_pair: Plausibility
    detect_seconds: float
    jobs: int

    @property
    def passed(self) -> bool:
        return all(p.passed for p in (self.plausibility_left, self.plausibility_right, self.plausibility_pair))


MAX_BASELINE_DEVIATION = 0.1
"""The calibrated baseline lies within this fraction of a nominal one given by the user (a rig's drawings)."""


def calibrate_stereo_images(left_paths: Sequence, right_paths: Sequence, board: BoardSpec, *,
                            aids: tuple[DetectionAids, DetectionAids] | None = None,
                            options: IntrinsicsOptions | None = None, names: tuple[str, str] = ("left", "right"),
                            modalities: tuple[str, str] = ("visible", "visible"), joint: bool = False,
                            nominal_baseline_m: float | None = None, jobs: int = 0,
                            progress: Progress | None = None) -> StereoRun:
    """Detect the board in both cameras' images (paired by order), calibrate the pair, check plausibility."""
    from .plausibility import MAX_RMS_PX, Check
    from .stereo import calibrate_stereo

    if len(left_paths) != len(right_paths):
        raise InputError(f"{len(left_paths)} left images but {len(right_paths)} right images",
                         key="--right", fix="give the images of both cameras in pairs (the same count, in the same "
                                            "order, e.g. left01..left11 and right01..right11)")
    aids = aids or (DetectionAids(), DetectionAids())
    t0 = time.perf_counter()
    total = 2 * len(left_paths)
    left = find_views(left_paths, board, aids[0], jobs=jobs,
                      progress=(lambda d, n, s: progress(d, total, s)) if progress else None)
    right = find_views(right_paths, board, aids[1], jobs=jobs,
                       progress=(lambda d, n, s: progress(n + d, total, s)) if progress else None)
    t_detect = time.perf_counter() - t0
    sizes = (common_size(left), common_size(right))
    for side, finds in (("left", left), ("right", right)):
        if not any(f.detection is not None for f in finds):
            raise InputError(f"board {board} not found in any of the {len(finds)} {side} images ({_names(finds)})",
                             fix=not_found_fix(board, aids[0 if side == "left" else 1]))
    result = calibrate_stereo([f.view for f in left], [f.view for f in right], board, sizes[0], sizes[1], options,
                              joint=joint, names=names)
    p_left = check_plausibility(result.left, modalities[0])
    p_right = check_plausibility(result.right, modalities[1])
    limit = max(MAX_RMS_PX[m] for m in modalities)
    checks = [Check("stereo_rms", f"{result.rms_px:.3f} px over {len(result.pairs)} pairs", f"{limit:g} px",
                    result.rms_px <= limit, "the two cameras' corners do not belong to the same board poses: "
                                            "pairs taken at different times, or labels that could not be matched")]
    if nominal_baseline_m is not None:
        dev = result.baseline_m / nominal_baseline_m - 1.0
        checks.append(Check("baseline", f"{1000 * result.baseline_m:.2f} mm, nominal {1000 * nominal_baseline_m:.2f} "
                                        f"mm ({100 * dev:+.1f} %)", f"+-{100 * MAX_BASELINE_DEVIATION:g} %",
                            abs(dev) <= MAX_BASELINE_DEVIATION,
                            "a wrong square size (the baseline scales with it), or a different rig"))
    return StereoRun(tuple(left), tuple(right), result, p_left, p_right, Plausibility(tuple(checks)), t_detect,
                     jobs or default_jobs())
