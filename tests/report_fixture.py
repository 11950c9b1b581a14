"""Edge cases of a calibrate output folder for the report tests, built through the typed details record.

Each starts from a REAL calibrate output (:func:`demo_output.calibrated_demo`) and changes its
:class:`lasercal.model.details.CalibrationDetails` with ``dataclasses.replace``, then writes it with the record's
own writer: a renamed or retyped field fails here or in the reader, not silently in the report.

    from report_fixture import edge_case_output
    out = edge_case_output(calibrated_demo(tmp_path_factory), tmp_path / "out", outlier=True, skipped="c004",
                           unmatched_fiducial="F6", spurious=True, repeatability=True)

Knobs: ``outlier`` (one thermal detection moved by (2.6, -1.8) px and listed in diagnostics.outliers), ``skipped``
(a capture id whose visible image is marked skipped), ``unmatched_fiducial`` (an id moved from the scan's fiducial
matches to the unmatched ones), ``spurious`` (one detection matched to no target), ``repeatability`` (an
OUT/repeatability_thermal.json as ``lasercal repeatability --out`` writes), ``sparse`` (no targets, no camera
intrinsics, no provenance, empty diagnostics, no fiducials, one image moved away without residuals).
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from demo_output import copy_output
from lasercal.geometry.pose import deviation_dict
from lasercal.model.details import (DETAILS_NAME, CalibrationDetails, DetectionDetails, Diagnostics, ImageDetails,
                                    Outlier, SkippedImage, load_details, write_details)

OUTLIER_SHIFT_PX = np.array([2.6, -1.8])
SKIP_REASON = "image saturated over 40% of its pixels (exposure too long?)"


def _with_image(d: CalibrationDetails, cid: str, cam: str, image: ImageDetails) -> CalibrationDetails:
    cap = d.captures[cid]
    return replace(d, captures={**d.captures, cid: replace(cap, cameras={**cap.cameras, cam: image})})


def _first_used(d: CalibrationDetails, cam: str) -> tuple[str, ImageDetails]:
    return next((cid, c.cameras[cam]) for cid, c in d.captures.items()
                if cam in c.cameras and c.cameras[cam].used and c.cameras[cam].residuals_px)


def with_outlier(d: CalibrationDetails) -> CalibrationDetails:
    cid, im = _first_used(d, "thermal")
    tid = next(iter(im.residuals_px))
    r = im.residuals_px[tid] + OUTLIER_SHIFT_PX
    dets = tuple(replace(x, uv=x.uv + OUTLIER_SHIFT_PX) if x.target == tid else x for x in im.detections)
    d = _with_image(d, cid, "thermal", replace(im, detections=dets, residuals_px={**im.residuals_px, tid: r}))
    return replace(d, diagnostics=replace(d.diagnostics, outliers=d.diagnostics.outliers + (
        Outlier(cid, "thermal", tid, float(np.hypot(*r))),)))


def with_skipped(d: CalibrationDetails, cid: str, cam: str = "visible") -> CalibrationDetails:
    im = d.captures[cid].cameras[cam]
    d = _with_image(d, cid, cam, ImageDetails(im.image, "skipped", SKIP_REASON))
    g = d.diagnostics
    return replace(d, diagnostics=replace(g, skipped=g.skipped + (SkippedImage(cid, cam, SKIP_REASON),),
                                          warnings=g.warnings + (f"capture {cid}: {cam} image skipped (saturated)",)))


def with_unmatched_fiducial(d: CalibrationDetails, fid: str) -> CalibrationDetails:
    s = d.scan
    return replace(d, scan=replace(s, fiducials={k: v for k, v in s.fiducials.items() if k != fid},
                                   unmatched_fiducials=s.unmatched_fiducials + (fid,)))


def with_spurious(d: CalibrationDetails) -> CalibrationDetails:
    cid, im = _first_used(d, "thermal")
    extra = DetectionDetails(im.detections[0].uv + [37.0, 21.0], np.array([0.5, 0.5]), "sphere", None)
    return _with_image(d, cid, "thermal", replace(im, detections=im.detections + (extra,)))


def sparse(d: CalibrationDetails, missing_image: Path) -> CalibrationDetails:
    cid, im = _first_used(d, "thermal")
    d = _with_image(d, cid, "thermal", replace(im, image=str(missing_image), residuals_px={}))
    return replace(d, targets={}, cameras={}, provenance=None, diagnostics=Diagnostics(),
                   scan=replace(d.scan, points=None, fiducials={}, unmatched_fiducials=(),
                                scanners_body=np.zeros((0, 3))))


def fake_repeatability(rng) -> dict:
    """Two commanded positions, five returns each, ~0.4 mm / ~0.25 mrad spread, in the layout of
    ``lasercal repeatability --json`` (the groups the report reads)."""
    groups = []
    k = 0
    for pan, tilt in ((0.0, 0.0), (0.225, 0.1)):
        devs = np.concatenate([rng.normal(scale=0.0004, size=(5, 3)), rng.normal(scale=0.00025, size=(5, 3))], axis=1)
        devs -= devs.mean(axis=0)
        per = []
        for dev in devs:
            k += 1
            per.append({"capture": f"r{k:03d}", "deviation": deviation_dict(dev)})
        groups.append({"pan_rad": pan, "tilt_rad": tilt, "n": len(devs),
                       "std": deviation_dict(devs.std(axis=0, ddof=1)), "mean": deviation_dict(devs.mean(axis=0)),
                       "max_abs": deviation_dict(np.abs(devs).max(axis=0)), "per_capture": per})
    return {"groups": groups, "schema_version": 1, "camera": "thermal"}


def edge_case_output(base_out: Path, out_dir: Path, *, outlier: bool = False, skipped: str | None = None,
                     unmatched_fiducial: str | None = None, spurious: bool = False, repeatability: bool = False,
                     sparse_details: bool = False, seed: int = 0) -> Path:
    """``out_dir`` with the calibration.yaml of ``base_out`` and its details changed as asked; returns it."""
    out = copy_output(base_out, out_dir, ("calibration.yaml",))
    d = load_details(Path(base_out) / DETAILS_NAME)
    if outlier:
        d = with_outlier(d)
    if skipped:
        d = with_skipped(d, skipped)
    if unmatched_fiducial:
        d = with_unmatched_fiducial(d, unmatched_fiducial)
    if spurious:
        d = with_spurious(d)
    if sparse_details:
        d = sparse(d, out / "moved.png")
    write_details(out / DETAILS_NAME, d)
    if repeatability:
        (out / "repeatability_thermal.json").write_text(json.dumps(fake_repeatability(np.random.default_rng(seed))))
    return out
