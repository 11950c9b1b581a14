"""Simulate a complete calibration session in the FORMATS.md layout, with its ground truth beside it.

``OUT/session.yaml``, ``OUT/scan.e57`` (+ ``scan.ply``), ``OUT/images/{thermal,visible}/cNNN.png``,
``OUT/streams/{camera}.csv`` (``frame,stamp`` of every frame of each stream, NUC gaps included) and
``OUT/truth.yaml`` (true poses, chain, offsets, targets; never read by the calibration).

The whole folder is built next to OUT and renamed into place at the end, so an interrupted run leaves nothing
half-written and an existing session is never overwritten.
"""

from __future__ import annotations

import datetime as dt
import os
import shutil
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from ..errors import InputError
from ..geometry.camera import CameraModel
from ..geometry.pantilt import PanTiltChain
from ..geometry.pose import deviation, invert, perturb, pose_dict, rot_z, T_from_R_t
from .layout import SiteOptions, build_site, scanner_pose
from .natural import NaturalOptions, build_natural_site, scene_to_dict
from .natural import lighting as natural_lighting
from .pantilt import PanTiltOptions, PanTiltSim
from .plans import PLANS, StreamOptions, capture_frames, make_plan, make_streams
from .render import (ThermalOptions, VisibleOptions, render_thermal_clean, render_visible_clean, thermal_counts,
                     visible_gray)
from .scanfiles import write_e57, write_ply
from .scanner import ScannerOptions, simulate_scan
from ..model.yamlio import write_yaml_atomic

START = dt.datetime(2026, 12, 12, 10, 0, 0, tzinfo=dt.timezone.utc)
SCENES = ("calibration", "natural")


@dataclass(frozen=True)
class SimOptions:
    """Everything the simulator can vary. Defaults imitate the ROAZ II seed's hardware.

    seed : the random seed (the session is a deterministic function of it and the options)
    plan, n_captures : the capture plan (see lasercal.sim.plans)
    scan_step_deg : angular step of the scanner (0.036 = FARO 1/5 resolution)
    scan_window : "auto" (a sector around the robot and the targets) or "full" (360 x 150 deg)
    n_scans : scan stations (1 or 2; 2 gives a multi-scan E57)
    georeferenced : the E57 file frame is UTM-like (eastings of 500 km) instead of a local site frame
    mounting_error : (deg, m) standard deviation of the true mounting around the drawing nominals
    write_ply : also write the scan as PLY (file frame, float64)
    e57_spherical : also store sphericalRange/Azimuth/Elevation in the E57 (twice the size)
    e57_coordinate_step_m : store E57 coordinates as scaled integers of this step (None: float64)
    positions : (pan, tilt) radians of plan "positions", one capture each, in order (``n_captures`` ignored)
    fixed_camera_every : body-mounted cameras are imaged in every N-th capture only (they see the same scene each
        time; a small demo keeps a few of their images)
    scene : "calibration" (targets, lasercal.sim.layout) or "natural" (no targets: a yard with walls, crates,
        posts, a warm machine and people, lasercal.sim.natural; ``natural`` says what it holds)
    """

    seed: int = 0
    plan: str = "calibration"
    n_captures: int = 12
    scan_step_deg: float = 0.036
    scan_window: str = "auto"
    range_sigma_m: float = 0.002
    n_scans: int = 1
    georeferenced: bool = True
    mounting_error: tuple[float, float] = (2.0, 0.03)
    pan_tilt: PanTiltOptions = field(default_factory=PanTiltOptions)
    site: SiteOptions = field(default_factory=SiteOptions)
    streams: StreamOptions = field(default_factory=StreamOptions)
    thermal_netd_k: float = 0.05
    visible_noise: float = 2.0
    write_ply: bool = True
    fixed_camera_every: int = 1
    e57_spherical: bool = True
    e57_coordinate_step_m: float | None = None
    scene: str = "calibration"
    natural: NaturalOptions = field(default_factory=NaturalOptions)
    positions: tuple = ()


def _true_pose(nominal: np.ndarray, rng, deg: float, m: float) -> np.ndarray:
    dev = np.concatenate([rng.normal(scale=m, size=3), rng.normal(scale=np.radians(deg), size=3)])
    return perturb(nominal, dev)


def T_file_body(georeferenced: bool, rng) -> np.ndarray:
    """Where the site sits in the scan file's frame: UTM-like (500 km eastings) or a local site frame."""
    yaw = rng.uniform(-np.pi, np.pi)
    if georeferenced:
        t = [531_000.0 + rng.uniform(0, 1000), 4_571_000.0 + rng.uniform(0, 1000), 12.0 + rng.uniform(0, 5)]
    else:
        t = rng.uniform(-20, 20, size=3)
    return T_from_R_t(rot_z(yaw)[:3, :3], t)


def _scan_window(T_body_scanner, points_body, margin_deg=4.0):
    """Azimuth and elevation windows (deg) of the scanner that cover ``points_body`` with a margin."""
    p = (points_body - T_body_scanner[:3, 3]) @ T_body_scanner[:3, :3]
    az = np.degrees(np.arctan2(p[:, 1], p[:, 0]))
    el = np.degrees(np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1])))
    c = np.degrees(np.angle(np.exp(1j * np.radians(az)).mean()))
    rel = (az - c + 180) % 360 - 180
    return ((c + rel.min() - margin_deg, c + rel.max() + margin_deg),
            (max(el.min() - margin_deg, -60.0), min(el.max() + margin_deg, 90.0)))


def visible_targets(scene, camera: CameraModel, T_body_cam, margin_px: float = 4.0) -> dict:
    """{target id: (u, v)} of the scene targets (not fiducials) whose centre projects into the image with a
    margin and is not hidden: the first surface along the ray to the centre belongs to the target itself."""
    out = {}
    targets = [t for t in scene.targets if not t.fiducial]
    if not targets:
        return out
    centres = np.array([t.center_body for t in targets])
    T_cam_body = invert(T_body_cam)
    p_cam = centres @ T_cam_body[:3, :3].T + T_cam_body[:3, 3]
    uv = camera.project(p_cam)
    ok = camera.in_image(uv, margin_px)
    eye = T_body_cam[:3, 3]
    hits = scene.raycast(eye, centres - eye)
    owners = scene.owners(hits.prim)
    for t, uvi, oki, owner in zip(targets, uv, ok, owners):
        if oki and owner == t.id:
            out[t.id] = (float(uvi[0]), float(uvi[1]))
    return out


def _points_in_view(camera: CameraModel, T_body_cam, points_body, margin_px: float = 4.0) -> int:
    """How many of ``points_body`` (K, 3) project into the image (no occlusion test)."""
    T_cam_body = invert(T_body_cam)
    uv = camera.project(np.asarray(points_body) @ T_cam_body[:3, :3].T + T_cam_body[:3, 3])
    return int(camera.in_image(uv, margin_px).sum())


def _target_specs(scene, site: SiteOptions, robot=None):
    """The session's ``scan.targets``: one spec per kind of scene target (FORMATS.md target spec); a scene without
    targets names the robot's fiducials (they are in every scan)."""
    size = {"sphere": ("diameter_m", site.sphere_diameter_m), "circle": ("diameter_m", site.disk_diameter_m),
            "checkerboard": ("size_m", site.checkerboard_size_m)}
    kinds = []
    for t in scene.targets:
        if not t.fiducial and t.kind not in kinds:
            kinds.append(t.kind)
    specs = [{"kind": k, size[k][0]: size[k][1]} for k in kinds]
    if not specs and robot is not None:
        f = robot.fiducial_target
        return {"kind": f.kind, **({"diameter_m": f.diameter_m} if f.diameter_m else {}),
                **({"size_m": f.size_m} if f.size_m else {})}
    return specs[0] if len(specs) == 1 else specs


def _apply_umask(root: Path) -> None:
    """Give the session the permissions a plain mkdir/open would (mkdtemp and temp files are private)."""
    umask = os.umask(0)
    os.umask(umask)
    for dirpath, _, files in os.walk(root):
        os.chmod(dirpath, 0o777 & ~umask)
        for f in files:
            os.chmod(os.path.join(dirpath, f), 0o666 & ~umask)


def _iso(seconds: float) -> str:
    return (START + dt.timedelta(seconds=float(seconds))).strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3] + "Z"


def simulate_session(robot, out_dir, options: SimOptions = SimOptions(),
                     progress: Callable[[str], None] | None = None) -> dict:
    """Render a session for ``robot`` (lasercal.model.Robot) into ``out_dir``; returns the truth dictionary.

    Raises InputError when ``out_dir`` already holds a session (results are never overwritten).
    """
    say = progress or (lambda msg: None)
    out_dir = Path(out_dir)
    if out_dir.exists() and any(out_dir.iterdir()):
        raise InputError("folder exists and is not empty", path=str(out_dir),
                         fix="choose a new --out folder (results are never overwritten)")
    if options.plan not in PLANS:
        raise InputError(f"unknown plan {options.plan!r}", key="--plan", fix=f"use one of {', '.join(PLANS)}")
    if (options.plan == "positions") != bool(options.positions):
        raise InputError("plan 'positions' and a list of positions go together", key="--positions",
                         fix="give --positions FILE (a plan from 'lasercal plan --json' or a pan_rad,tilt_rad CSV)")
    if options.positions and not robot.pan_tilts:
        raise InputError(f"robot '{robot.name}' has no pan-tilt, so pan-tilt positions mean nothing",
                         path=str(robot.path), key="--positions", fix="drop --positions")
    rng = np.random.default_rng(options.seed)
    deg, m = options.mounting_error

    # --- true mounting -----------------------------------------------------------------------------------------
    true_cam = {}
    for name, cam in robot.cameras.items():
        if cam.mount == "body":
            true_cam[name] = _true_pose(cam.nominal_T_body_cam, rng, deg, m)
    true_chain = {}
    for name, ptu in robot.pan_tilts.items():
        n = ptu.nominal
        true_chain[name] = PanTiltChain(_true_pose(n.T_body_pan, rng, deg, m),
                                        _true_pose(n.T_pan_tilt, rng, deg / 4, m / 6),
                                        _true_pose(n.T_tilt_cam, rng, deg, m / 3))
    pt_opts = replace(options.pan_tilt, encoders=bool(next(iter(robot.pan_tilts.values())).encoders)
                      if robot.pan_tilts else options.pan_tilt.encoders)
    ptus = {name: PanTiltSim(chain, pt_opts, rng) for name, chain in true_chain.items()}

    # --- the site -------------------------------------------------------------------------------------------------
    T_body_scanners = [scanner_pose(robot.name, rng, k) for k in range(options.n_scans)]
    eyes = [true_cam[c] for c in true_cam] + [ch.T_body_cam(0, 0) for ch in true_chain.values()]
    eye = np.mean([T[:3, 3] for T in eyes], axis=0) if eyes else np.array([1.0, 0.0, 1.0])
    if options.scene not in SCENES:
        raise InputError(f"unknown scene {options.scene!r}", key="--scene", fix=f"use one of {', '.join(SCENES)}")
    if options.scene == "natural":
        scene = build_natural_site(robot, rng, options.natural, T_body_scanners[0][:3, 3], eye)
    else:
        scene = build_site(robot, rng, options.site, T_body_scanners[0][:3, 3], eye)
    T_file_b = T_file_body(options.georeferenced, rng)

    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.tmp-", dir=out_dir.parent if out_dir.parent.exists()
                                else None))
    try:
        truth = _render_all(robot, scene, options, rng, tmp, out_dir, true_cam, true_chain, ptus, T_body_scanners,
                            T_file_b, say)
        out_dir.parent.mkdir(parents=True, exist_ok=True)
        if out_dir.exists():
            out_dir.rmdir()  # empty (checked above)
        os.replace(tmp, out_dir)
        _apply_umask(out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return truth


def _render_all(robot, scene, options, rng, tmp, out_dir, true_cam, true_chain, ptus, T_body_scanners, T_file_b,
                say) -> dict:
    """Render the scans and captures into ``tmp`` and write session.yaml and truth.yaml there."""
    # --- scan ---------------------------------------------------------------------------------------------------
    interest = np.array([t.center_body for t in scene.targets])
    if scene.interest_body is not None:
        interest = np.concatenate([interest.reshape(-1, 3), scene.interest_body])
    scans, scan_truth = [], []
    for k, T_body_scanner in enumerate(T_body_scanners):
        if options.scan_window == "full":
            az, el = (-180.0, 180.0), (-60.0, 90.0)
        else:
            az, el = _scan_window(T_body_scanner, interest)
        sopt = ScannerOptions(step_deg=options.scan_step_deg, azimuth_deg=az, elevation_deg=el,
                              range_sigma_m=options.range_sigma_m)
        say(f"scan {k + 1}/{len(T_body_scanners)}: ray casting {az[1] - az[0]:.0f} x {el[1] - el[0]:.0f} deg "
            f"at {options.scan_step_deg} deg")
        scan = simulate_scan(scene, T_body_scanner, sopt, rng)
        T_file_scanner = T_file_b @ T_body_scanner
        scans.append((f"station{k + 1}", scan, T_file_scanner))
        owners = scene.owners(scan.prim[~scan.invalid])
        ids, counts = np.unique(owners.astype(str), return_counts=True)
        scan_truth.append({"name": f"station{k + 1}", "T_body_scanner": pose_dict(T_body_scanner),
                           "T_file_scan": pose_dict(T_file_scanner), "grid": [int(scan.rows), int(scan.cols)],
                           "valid_points": int((~scan.invalid).sum()),
                           "points_on_target": {str(i): int(c) for i, c in zip(ids, counts)
                                                if i.startswith(("S", "F")) or i in {f.id for f in
                                                                                     robot.fiducials}}})
    say(f"writing scan.e57 ({sum(int((~s.invalid).sum()) for _, s, _ in scans):,} valid points)")
    write_e57(tmp / "scan.e57", scans, spherical=options.e57_spherical,
              coordinate_step_m=options.e57_coordinate_step_m)
    if options.write_ply:
        pts, inten = [], []
        for _, s, T in scans:
            valid = ~s.invalid
            p = s.xyz[valid]
            pts.append(p @ T[:3, :3].T + T[:3, 3])
            inten.append(s.intensity[valid])
        write_ply(tmp / "scan.ply", np.concatenate(pts), np.concatenate(inten))

    # --- captures ------------------------------------------------------------------------------------------------
    cams = robot.cameras
    ptu_cams = {n: c for n, c in cams.items() if c.mount != "body"}
    score = None
    if ptu_cams:
        cname, cspec = next(iter(ptu_cams.items()))
        chain = true_chain[cspec.mount]

        def score(pan, tilt):
            if scene.interest_body is not None:  # no targets: aim at the scene's objects
                return _points_in_view(cspec.intrinsics, chain.T_body_cam(pan, tilt), scene.interest_body)
            return len(visible_targets(scene, cspec.intrinsics, chain.T_body_cam(pan, tilt)))
    plan = make_plan(options.plan, options.n_captures, rng, score, positions=options.positions)
    duration = (len(plan) + 2) * options.streams.settle_s
    thermal_s, visible_s, nucs = make_streams(duration, rng, options.streams)
    frames = capture_frames(len(plan), thermal_s, visible_s, options.streams)
    streams_dir = tmp / "streams"
    streams_dir.mkdir()
    for name, stamps in (("thermal", thermal_s), ("visible", visible_s)):
        lines = ["frame,stamp"] + [f"{i},{s:.6f}" for i, s in enumerate(stamps)]
        (streams_dir / f"{name}.csv").write_text("\n".join(lines) + "\n")

    topt = ThermalOptions(netd_k=options.thermal_netd_k)
    vopt = VisibleOptions(noise_sigma=options.visible_noise)
    if options.scene == "natural":
        vopt = replace(vopt, **natural_lighting(options.natural))
    fixed_clean = {}
    for name, cam in cams.items():
        (tmp / "images" / name).mkdir(parents=True, exist_ok=True)
        if cam.mount == "body":
            say(f"rendering {name} ({cam.intrinsics.width}x{cam.intrinsics.height}, fixed: once)")
            if cam.modality == "thermal":
                fixed_clean[name] = render_thermal_clean(scene, cam.intrinsics, true_cam[name], topt)
            else:
                fixed_clean[name] = render_visible_clean(scene, cam.intrinsics, true_cam[name], vopt)

    captures_yaml, captures_truth = [], {}
    for k, (pc, (fi, fj)) in enumerate(zip(plan, frames)):
        say(f"capture {pc.id} ({k + 1}/{len(plan)})")
        stamp = _iso(thermal_s[fi])
        entry = {"id": pc.id, "stamp": stamp}
        ctruth = {"group": pc.group, "thermal_frame": int(fi), "visible_frame": int(fj), "cameras": {}}
        moves = {}
        if ptus and pc.commanded is not None:
            entry["pan_tilt"] = {}
            for pname, sim in ptus.items():
                if pc.excursion is not None:
                    sim.move(*pc.excursion)
                mv = sim.move(*pc.commanded)
                moves[pname] = mv
                entry["pan_tilt"][pname] = {"pan_rad": round(mv["reported"][0], 9),
                                            "tilt_rad": round(mv["reported"][1], 9)}
                ctruth.setdefault("pan_tilt", {})[pname] = {
                    "commanded_rad": list(mv["commanded"]), "true_rad": list(mv["true"]),
                    "reported_rad": list(mv["reported"]),
                    "excursion_rad": list(pc.excursion) if pc.excursion else None}
        entry["images"] = {}
        for name, cam in cams.items():
            if cam.mount == "body" and k % max(options.fixed_camera_every, 1):
                continue
            T_body_cam = true_cam[name] if cam.mount == "body" else moves[cam.mount]["T_body_cam"]
            rel = f"images/{name}/{pc.id}.png"
            if cam.modality == "thermal":
                clean = fixed_clean.get(name)
                if clean is None:
                    clean = render_thermal_clean(scene, cam.intrinsics, T_body_cam, topt)
                img = thermal_counts(clean, rng, topt)
            else:
                clean = fixed_clean.get(name)
                if clean is None:
                    clean = render_visible_clean(scene, cam.intrinsics, T_body_cam, vopt)
                img = visible_gray(clean, rng, vopt)
            if not cv2.imwrite(str(tmp / rel), img):
                raise OSError(f"could not write {tmp / rel}")
            entry["images"][name] = rel
            ctruth["cameras"][name] = {"T_body_cam": pose_dict(T_body_cam),
                                       "targets_px": {tid: [round(u, 4), round(v, 4)] for tid, (u, v) in
                                                      visible_targets(scene, cam.intrinsics, T_body_cam).items()}}
        captures_yaml.append(entry)
        captures_truth[pc.id] = ctruth

    robot_rel = os.path.relpath(Path(robot.path).resolve(), Path(out_dir).resolve().parent / out_dir.name)
    session = {"schema_version": 1, "robot": robot_rel,
               "scan": {"file": "scan.e57", "targets": _target_specs(scene, options.site, robot)},
               "captures": captures_yaml}
    header = [f"lasercal simulated session, seed {options.seed}, plan {options.plan}",
              "ground truth is in truth.yaml (not read by the calibration)"]
    write_yaml_atomic(tmp / "session.yaml", session, header_lines=header)

    T_body_file = invert(T_file_b)
    truth = {
        "schema_version": 1, "robot": robot.name, "seed": options.seed, "plan": options.plan,
        "scene_kind": options.scene,
        "T_body_scan": pose_dict(T_body_file),
        "scans": scan_truth,
        "cameras": {n: {"T_body_cam": pose_dict(T), "nominal_error": [float(v) for v in deviation(
            cams[n].nominal_T_body_cam, T)]} for n, T in true_cam.items()},
        "pan_tilts": {n: {"T_body_pan": pose_dict(c.T_body_pan), "T_pan_tilt": pose_dict(c.T_pan_tilt),
                          "T_tilt_cam": pose_dict(c.T_tilt_cam),
                          "zero_offset_rad": list(map(float, options.pan_tilt.zero_offset_rad)),
                          "encoders": bool(ptus[n].options.encoders),
                          "jitter_rad": float(options.pan_tilt.jitter_rad),
                          "encoder_noise_rad": float(options.pan_tilt.encoder_noise_rad)}
                      for n, c in true_chain.items()},
        "targets": [{"id": t.id, "kind": t.kind, "size_m": float(t.size_m), "fiducial": bool(t.fiducial),
                     "center_body": [float(v) for v in t.center_body],
                     "center_scan": [float(v) for v in (T_file_b[:3, :3] @ t.center_body + T_file_b[:3, 3])],
                     "normal_body": [float(v) for v in t.normal_body]} for t in scene.targets],
        "streams": {"thermal_hz": options.streams.thermal_hz, "visible_hz": options.streams.visible_hz,
                    "nuc_gaps_s": [[float(a), float(b)] for a, b in nucs], "start": _iso(0.0)},
        "captures": captures_truth,
        "scene": scene_to_dict(scene),
    }
    write_yaml_atomic(tmp / "truth.yaml", truth, header_lines=["ground truth of a simulated lasercal session"])
    return truth
