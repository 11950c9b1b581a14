"""A fake ``lasercal calibrate`` output folder for report tests: ``calibration.yaml`` + ``calibration_details.json``.

Built from a simulated session's ``truth.yaml`` (the bundled ``scans/roaz2_demo`` by default; or a fresh one from
:func:`simulate_fixture_session`) plus small seeded perturbations, in the layout the lead's ``calibrate`` writes
(schema_version 1 of calibration_details.json, see lasercal/report/html.py). Nothing here is estimated: poses are
the truth moved by ~1 mm / ~0.5 mrad, detections are the true projected centres plus pixel noise.

    from tests.report_fixture import build_report_fixture
    out = build_report_fixture(tmp_path / "out")          # Path to the folder
    build_report_fixture(out, repeatability=False, outlier=False, skipped=None, unmatched_fiducial=None)

Knobs that exercise the report's optional parts: ``repeatability`` (the block is absent when False), ``outlier``
(one detection moved by ~3 px and listed in diagnostics.outliers), ``skipped`` (a capture id whose visible image is
marked skipped), ``unmatched_fiducial`` (an id left out of the scan's fiducial matches), ``spurious`` (one
detection matched to no target).
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import shlex
from pathlib import Path

import numpy as np

from lasercal import __version__
from lasercal.geometry.pantilt import PanTiltChain
from lasercal.geometry.pose import T_from_pose_dict, deviation_dict, perturb, pose_dict
from lasercal.model import (CameraResult, CaptureResult, Calibration, load_robot, load_session, read_yaml,
                            write_calibration)

ROOT = Path(__file__).resolve().parents[1]
DEMO_SESSION = ROOT / "scans" / "roaz2_demo"

# Noise of the fake estimate (standard deviations): pose (metres, radians) and detections (pixels).
POSE_SIGMA = {"visible": (0.0008, 0.0003), "thermal": (0.0015, 0.0006)}
PX_SIGMA = {"visible": 0.20, "thermal": 0.12}


def simulate_fixture_session(out_dir, seed: int = 1) -> Path:
    """A fresh simulated ROAZ II session (4 captures, coarse 0.3 deg scan, no PLY): about a minute."""
    from lasercal.sim.session import SimOptions, simulate_session

    simulate_session(load_robot(ROOT / "robots" / "roaz2.yaml"), out_dir,
                     SimOptions(seed=seed, n_captures=4, scan_step_deg=0.3, write_ply=False))
    return Path(out_dir)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return "sha256:" + h.hexdigest()


def _noisy_pose(T, rng, sigma_m: float, sigma_rad: float) -> np.ndarray:
    return perturb(T, np.concatenate([rng.normal(scale=sigma_m, size=3), rng.normal(scale=sigma_rad, size=3)]))


def _sigma(sigma_m: float, sigma_rad: float, rng) -> dict:
    s = np.concatenate([np.full(3, sigma_m), np.full(3, sigma_rad)]) * rng.uniform(0.7, 1.3, size=6)
    return deviation_dict(s)


def _pose_json(T) -> dict:
    return pose_dict(T)


def build_report_fixture(out_dir, session_dir=DEMO_SESSION, *, seed: int = 0, repeatability: bool = True,
                         outlier: bool = True, skipped: str | None = "c004", unmatched_fiducial: str | None = "F6",
                         spurious: bool = True) -> Path:
    """Write ``out_dir/calibration.yaml`` and ``out_dir/calibration_details.json`` for ``session_dir``.

    ``session_dir`` must hold ``session.yaml`` and the simulator's ``truth.yaml``. Returns ``out_dir``.
    """
    rng = np.random.default_rng(seed)
    session_dir = Path(session_dir).resolve()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    session = load_session(session_dir / "session.yaml")
    robot, robot_path = session.robot, Path(session.robot_path).resolve()
    truth = read_yaml(session_dir / "truth.yaml")
    command = shlex.join(["lasercal", "calibrate", str(session_dir), "--out", str(out_dir)])

    # --- the scan side ------------------------------------------------------------------------------------------
    T_body_scan_true = T_from_pose_dict(truth["T_body_scan"])
    T_body_scan = _noisy_pose(T_body_scan_true, rng, 0.0008, 0.0002)
    points_on_target: dict[str, int] = {}
    for s in truth["scans"]:
        for tid, n in s.get("points_on_target", {}).items():
            points_on_target[tid] = points_on_target.get(tid, 0) + int(n)
    fiducials, targets = {}, {}
    for t in truth["targets"]:
        xyz = np.asarray(t["center_body"], dtype=float)
        n = points_on_target.get(t["id"], 0)
        if t["fiducial"]:
            if t["id"] != unmatched_fiducial:
                fiducials[t["id"]] = {"residual_m": float(abs(rng.normal(scale=0.0012))),
                                      "xyz_body": (xyz + rng.normal(scale=0.001, size=3)).tolist()}
        elif n >= 10:  # the calibration drops targets with too few scan returns
            s = 0.003 / np.sqrt(n) * 5
            targets[t["id"]] = {"kind": t["kind"], "xyz_body": (xyz + rng.normal(scale=s, size=3)).tolist(),
                                "sigma_m": [float(s), float(s), float(s * 1.3)], "n_points": int(n)}
    scanners_body = [T_from_pose_dict(s["T_body_scanner"])[:3, 3].tolist() for s in truth["scans"]]

    # --- cameras ------------------------------------------------------------------------------------------------
    cameras_json, camera_results = {}, {}
    chains = {}
    for pname, chain in truth.get("pan_tilts", {}).items():
        chains[pname] = PanTiltChain(*(_noisy_pose(T_from_pose_dict(chain[k]), rng, 0.0006, 0.0003)
                                       for k in ("T_body_pan", "T_pan_tilt", "T_tilt_cam")))
    for name, spec in robot.cameras.items():
        cm = spec.intrinsics
        cameras_json[name] = {"modality": spec.modality, "mount": spec.mount, "width": cm.width,
                              "height": cm.height, "K": cm.K.ravel().tolist(), "dist": cm.dist.tolist(),
                              "distortion_model": cm.distortion_model}

    # --- captures -----------------------------------------------------------------------------------------------
    captures_json, capture_results = {}, {}
    residuals_all: dict[str, list] = {n: [] for n in robot.cameras}
    outliers = []
    outlier_done = not outlier
    spurious_done = not spurious
    for cap in session.captures:
        ct = truth["captures"][cap.id]
        pan_tilt = {p: [float(pan), float(tilt)] for p, (pan, tilt) in cap.pan_tilt.items()}
        per_cam, per_cal = {}, {}
        for cam, image in cap.images.items():
            if cam == "visible" and cap.id == skipped:
                per_cam[cam] = {"image": str(image), "status": "skipped",
                                "reason": "image saturated over 40% of its pixels (exposure too long?)",
                                "detections": [], "reprojected": {}, "residuals_px": {}, "rms_px": None,
                                "T_body_cam": None}
                continue
            modality = robot.cameras[cam].modality
            px_sigma = PX_SIGMA[modality]
            detections, reprojected, residuals = [], {}, {}
            for tid, uv_true in ct["cameras"][cam]["targets_px"].items():
                if tid not in targets:
                    continue
                uv_true = np.asarray(uv_true, dtype=float)
                uv_det = uv_true + rng.normal(scale=px_sigma, size=2)
                uv_rep = uv_true + rng.normal(scale=px_sigma * 0.3, size=2)
                if not outlier_done and modality == "thermal":
                    uv_det = uv_det + np.array([2.6, -1.8])
                    outlier_done = True
                    outliers.append({"capture": cap.id, "camera": cam, "target": tid,
                                     "residual_px": float(np.linalg.norm(uv_det - uv_rep))})
                detections.append({"uv": uv_det.tolist(), "sigma_px": [px_sigma, px_sigma],
                                   "kind": targets[tid]["kind"], "target": tid})
                reprojected[tid] = uv_rep.tolist()
                residuals[tid] = (uv_det - uv_rep).tolist()
            if not spurious_done and detections:
                u, v = detections[0]["uv"]
                detections.append({"uv": [u + 37.0, v + 21.0], "sigma_px": [0.5, 0.5], "kind": "blob",
                                   "target": None})
                spurious_done = True
            bad = {(o["capture"], o["camera"], o["target"]) for o in outliers}
            inl = [r for tid, r in residuals.items() if (cap.id, cam, tid) not in bad]
            rms = float(np.sqrt(np.mean(np.sum(np.square(inl), axis=1)))) if inl else None
            residuals_all[cam].extend(inl)
            T_true = T_from_pose_dict(ct["cameras"][cam]["T_body_cam"])
            sm, sr = POSE_SIGMA[modality]
            T_est = _noisy_pose(T_true, rng, sm * 2, sr * 2)
            per_cam[cam] = {"image": str(image), "status": "ok", "reason": None, "detections": detections,
                            "reprojected": reprojected, "residuals_px": residuals, "rms_px": rms,
                            "T_body_cam": _pose_json(T_est)}
            per_cal[cam] = CaptureResult(T_est, _sigma(sm * 2, sr * 2, rng), rms, len(inl))
        captures_json[cap.id] = {"pan_tilt": pan_tilt, "cameras": per_cam}
        capture_results[cap.id] = per_cal

    for name, spec in robot.cameras.items():
        sm, sr = POSE_SIGMA[spec.modality]
        res = residuals_all[name]
        rms = float(np.sqrt(np.mean(np.sum(np.square(res), axis=1)))) if res else None
        if spec.mount == "body":
            T_true = T_from_pose_dict(truth["cameras"][name]["T_body_cam"])
            camera_results[name] = CameraResult(spec.frame, "body", _noisy_pose(T_true, rng, sm, sr),
                                                _sigma(sm, sr, rng), rms)
        else:
            camera_results[name] = CameraResult(spec.frame, spec.mount, None, _sigma(sm, sr, rng), rms)

    cal = Calibration(robot=robot.name, body_frame=robot.body_frame, generated={"command": command},
                      T_body_scan=T_body_scan, T_body_scan_rms_m=0.0011, cameras=camera_results,
                      pan_tilts=chains, captures=capture_results)
    write_calibration(out_dir / "calibration.yaml", cal, command=command)

    # --- inputs and diagnostics ---------------------------------------------------------------------------------
    inputs = {"session.yaml": _sha256(session_dir / "session.yaml"), "robot": _sha256(robot_path)}
    for spec in robot.cameras.values():
        inputs[f"intrinsics/{spec.name}"] = _sha256(spec.intrinsics_path)
    inputs["scan"] = _sha256(session.scan_file)
    for cap in session.captures:
        for cam, image in cap.images.items():
            inputs[f"{cap.id}/{cam}"] = _sha256(image)
    warnings = []
    if skipped:
        warnings.append(f"capture {skipped}: visible image skipped (saturated); 1 of "
                        f"{sum('visible' in c.images for c in session.captures)} visible images not used")
    dropped = sorted(t["id"] for t in truth["targets"] if not t["fiducial"] and t["id"] not in targets)
    if dropped:
        warnings.append(f"targets {', '.join(dropped)}: fewer than 10 scan points; not used")
    if unmatched_fiducial:
        warnings.append(f"fiducial {unmatched_fiducial} was not found in the scan (occluded?)")
    details = {
        "schema_version": 1, "command": command,
        "time": dt.datetime.now(dt.timezone.utc).replace(tzinfo=None).isoformat(timespec="seconds") + "Z",
        "lasercal_version": __version__, "session": str(session_dir / "session.yaml"),
        "robot_file": str(robot_path), "inputs": inputs,
        "scan": {"file": str(session.scan_file), "points": int(sum(s["valid_points"] for s in truth["scans"])),
                 "T_body_scan_sigma_at_fiducials": _sigma(0.0006, 0.00015, rng), "fiducials": fiducials,
                 "unmatched_fiducials": [unmatched_fiducial] if unmatched_fiducial else [],
                 "scanners_body": scanners_body},
        "targets": targets, "cameras": cameras_json, "captures": captures_json,
        "diagnostics": {"warnings": warnings, "outliers": outliers,
                        "skipped": [{"capture": skipped, "camera": "visible", "reason": "image saturated"}]
                        if skipped else [],
                        "chi2_reduced": 1.07,
                        "degeneracy": [{"code": "weak_axis", "subject": "thermal",
                                        "message": "roll is 3x less certain than pitch (few captures at tilt > 0)"}],
                        "loo_px": {tid: float(rng.uniform(0.08, 0.45)) for tid in targets}},
    }
    if repeatability:
        details["repeatability"] = _fake_repeatability(rng)
    (out_dir / "calibration_details.json").write_text(json.dumps(details, indent=1) + "\n")
    return out_dir


def _fake_repeatability(rng) -> dict:
    """Two commanded positions, five returns each, ~0.4 mm / ~0.25 mrad spread (the thermal camera's)."""
    groups = []
    k = 0
    for pan, tilt in ((0.0, 0.0), (0.225, 0.1)):
        devs = np.concatenate([rng.normal(scale=0.0004, size=(5, 3)), rng.normal(scale=0.00025, size=(5, 3))], axis=1)
        devs -= devs.mean(axis=0)
        per = []
        for d in devs:
            k += 1
            per.append({"capture": f"r{k:03d}", "deviation": deviation_dict(d)})
        groups.append({"pan_rad": pan, "tilt_rad": tilt, "n": len(devs),
                       "std": deviation_dict(devs.std(axis=0, ddof=1)), "mean": deviation_dict(devs.mean(axis=0)),
                       "max_abs": deviation_dict(np.abs(devs).max(axis=0)), "per_capture": per})
    return {"camera": "thermal", "groups": groups}
