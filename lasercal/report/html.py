"""The calibration report: ``OUT/report.html`` (one self-contained file) and ``OUT/report.png`` (one-page summary).

Reads what ``lasercal calibrate`` wrote into OUT:

- ``calibration.yaml`` (FORMATS.md "Result"; required), loaded with :func:`lasercal.model.load_calibration`;
- ``calibration_details.json`` (optional), read with :func:`lasercal.model.details.load_details` into a
  :class:`~lasercal.model.details.CalibrationDetails`: command, time, version, session and robot paths, input
  hashes, the scan registration (fiducial residuals, scanner origins), the scan targets, the cameras' intrinsics,
  per capture and camera the image, detections, reprojected targets, residuals, RMS and pose, diagnostics
  (warnings, outliers, leave-one-out errors);
- ``repeatability_<camera>.json`` (optional, written by ``lasercal repeatability ... --out OUT``).

A missing details file leaves its sections "not available" (said in the report); an invalid one is an error
naming the file, the key and the fix (the reader is strict), never a half-drawn report. The HTML
embeds every image as ``data:image/png;base64``, carries its CSS inline and loads nothing from elsewhere (no
scripts, fonts or links), so it can be mailed or archived alone. Units in the report: positions in metres, their
sigma and deviations in millimetres; rotations as URDF roll-pitch-yaw in degrees, their sigma (about the body axes,
FORMATS.md) in milliradians; image errors in pixels.
"""

from __future__ import annotations

import base64
import datetime as _dt
import html
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import __version__
from ..errors import InputError
from ..geometry.pose import AXES, deviation, xyz_rpy_from_T
from ..model.details import DETAILS_NAME, CalibrationDetails, ImageDetails
from ..model.files import read_text
from . import figures

CALIBRATION_NAME = "calibration.yaml"
REPORT_HTML = "report.html"
REPORT_PNG = "report.png"
NA = "not available"

SECTIONS = (
    ("summary", "Summary"),
    ("poses", "Camera poses"),
    ("residuals", "Reprojection residuals"),
    ("images", "Detections and reprojected targets"),
    ("scene", "Scene"),
    ("scan", "Scan registration and targets"),
    ("repeatability", "Repeatability"),
    ("thermal_model", "Thermal 3D model"),
    ("verify", "Check without targets (verify)"),
    ("diagnostics", "Warnings and outliers"),
    ("provenance", "Inputs and command"),
)
"""(id, heading) of the report's sections, in page order; every one is always present."""


# --- inputs ----------------------------------------------------------------------------------------------------------

@dataclass
class ReportInputs:
    """What the report is made from. ``details`` is None when calibration_details.json is absent (``notes`` then
    says so, shown in the report); ``repeatability``: {camera: [group, ...]} from OUT/repeatability_*.json."""

    out_dir: Path
    calibration: object
    details: CalibrationDetails | None = None
    robot: object | None = None
    notes: list = field(default_factory=list)
    repeatability: dict = field(default_factory=dict)
    own_images: frozenset = frozenset()
    """The session's own image files (resolved paths, from the session.yaml the details name): the only files the
    report embeds, whatever else a details file points at."""


def session_images(session_file) -> frozenset:
    """Resolved paths of every image a session.yaml names (empty when it cannot be read)."""
    from ..errors import LasercalError
    from ..model.yamlio import read_yaml

    try:
        data = read_yaml(session_file)
    except LasercalError:
        return frozenset()
    base = Path(session_file).parent
    out = set()
    for cap in data.get("captures") or []:
        images = cap.get("images") if isinstance(cap, dict) else None
        for rel in (images.values() if isinstance(images, dict) else ()):
            if isinstance(rel, str):
                out.add(str((base / rel).resolve()))
    return frozenset(out)


def load_report_inputs(out_dir, extra_dir=None) -> ReportInputs:
    """Read OUT/calibration.yaml (required), OUT/calibration_details.json (optional) and OUT/repeatability_*.json.

    Raises :class:`InputError` when OUT or its calibration.yaml is missing, and the details reader's
    ValidationError / InputError (naming file, key and fix) when the details file is invalid or of another
    schema_version.
    """
    from ..model import load_calibration, load_robot
    from ..model.details import load_details

    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        raise InputError("is not a folder", path=str(out_dir), fix="give the --out folder of lasercal calibrate")
    cal_path = out_dir / CALIBRATION_NAME
    if not cal_path.is_file():
        raise InputError(f"has no {CALIBRATION_NAME}", path=str(out_dir),
                         fix="run 'lasercal calibrate SESSION --out OUT' first, or give the folder it wrote")
    from ..model.history import published_file

    cal_path = published_file(cal_path)  # the version's own file: the details beside it are of the same run
    inputs = ReportInputs(out_dir, load_calibration(cal_path))
    det_path = cal_path.parent / DETAILS_NAME
    if det_path.is_file():
        inputs.details = load_details(det_path)
        inputs.own_images = session_images(inputs.details.session)
    else:
        inputs.notes.append(f"{DETAILS_NAME} is missing: detections, images, residuals and inputs are not shown")
    # repeatability results kept beside the calibration (lasercal repeatability ... --out OUT writes
    # OUT/repeatability_<camera>.json); extra_dir: the output folder of a version being assembled
    folders = [out_dir] + ([Path(extra_dir)] if extra_dir is not None else [])
    for path in sorted(p for folder in folders for p in folder.glob("repeatability_*.json")):
        try:
            rep = json.loads(read_text(path, "repeatability result"))
        except (InputError, json.JSONDecodeError) as exc:
            inputs.notes.append(f"{path.name} could not be read ({str(exc)[:160]})")
            continue
        if isinstance(rep, dict) and isinstance(rep.get("groups"), list):
            inputs.repeatability[str(rep.get("camera") or path.stem[len("repeatability_"):])] = rep["groups"]
    robot_file = inputs.details.robot_file if inputs.details is not None else None
    if robot_file is not None and Path(robot_file).is_file():
        try:
            inputs.robot = load_robot(robot_file)
        except Exception as exc:  # the report still renders from the results alone (and quotes nothing of it)
            inputs.notes.append(f"robot file {robot_file} could not be read ({type(exc).__name__}); the report is "
                                f"drawn from the results alone")
    return inputs


def _num(v) -> float | None:
    try:
        v = float(v)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


# --- formatting ------------------------------------------------------------------------------------------------------

esc = html.escape


def _na(text: str = NA) -> str:
    return f'<span class="na">{esc(text)}</span>'


def fmt_m(v, nd: int = 4) -> str:
    v = _num(v)
    return NA if v is None else f"{v:.{nd}f} m"


def fmt_mm(v_m, nd: int = 2) -> str:
    v = _num(v_m)
    return NA if v is None else f"{v * 1e3:.{nd}f} mm"


def fmt_mrad(v_rad, nd: int = 2) -> str:
    v = _num(v_rad)
    return NA if v is None else f"{v * 1e3:.{nd}f} mrad"


def fmt_deg(v_rad, nd: int = 3) -> str:
    v = _num(v_rad)
    return NA if v is None else f"{math.degrees(v):.{nd}f}°"


def fmt_px(v, nd: int = 2) -> str:
    """Pixels; one more digit below 0.1 px so that a tiny RMS does not read as 0.00."""
    v = _num(v)
    if v is None:
        return NA
    return f"{v:.{nd + 1}f} px" if 0 < abs(v) < 0.1 else f"{v:.{nd}f} px"


def fmt_rad(v, nd: int = 4) -> str:
    v = _num(v)
    return NA if v is None else f"{v:.{nd}f} rad"


def _cell(value: str, sigma: str | None = None) -> str:
    v = _na() if value == NA else esc(value)
    s = "" if sigma is None else (f'<span class="s">± {esc(sigma)}</span>' if sigma != NA
                                  else '<span class="s na">± n/a</span>')
    return f'<td class="num"><span class="v">{v}</span>{s}</td>'


def _td(text, cls: str | None = None) -> str:
    if text is None or text == NA:
        return f'<td{f" class={cls!r}" if cls else ""}>{_na()}</td>'
    return f'<td{f" class={cls!r}" if cls else ""}>{esc(str(text))}</td>'


def _img(png: bytes, alt: str, cls: str = "fig") -> str:
    w, h = figures.png_size(png)
    data = base64.b64encode(png).decode("ascii")
    return (f'<img class="{cls}" alt="{esc(alt)}" width="{w}" height="{h}" '
            f'src="data:image/png;base64,{data}">')


def _plural(n: int, word: str) -> str:
    return f"{n} {word}" + ("" if n == 1 else "s")


# --- the model of the page ---------------------------------------------------------------------------------------

@dataclass
class CameraInfo:
    name: str
    modality: str
    mount: str
    frame: str
    width: int | None
    height: int | None
    K: np.ndarray | None
    dist: list | None
    distortion_model: str | None
    colour: str


def _cameras(inputs: ReportInputs) -> dict[str, CameraInfo]:
    cal, details, robot = inputs.calibration, inputs.details, inputs.robot
    recorded = details.cameras if details is not None else {}
    out = {}
    names = list(cal.cameras) + [n for n in recorded if n not in cal.cameras]
    for i, name in enumerate(names):
        d = recorded.get(name)
        spec = robot.cameras.get(name) if robot is not None else None
        intr = spec.intrinsics if spec else None
        res = cal.cameras.get(name)
        modality = (d.modality if d else None) or (spec.modality if spec else None) or \
            ("thermal" if "thermal" in name.lower() else "visible")
        if d is not None:
            K, width, height, dist, model = d.K, d.width, d.height, [float(v) for v in d.dist], d.distortion_model
        elif intr is not None:
            K, width, height, dist, model = intr.K, intr.width, intr.height, intr.dist.tolist(), intr.distortion_model
        else:
            K = width = height = dist = model = None
        out[name] = CameraInfo(name, str(modality), (res.mount if res else (d.mount if d else None)) or "?",
                               res.frame if res else (spec.frame if spec else "?"),
                               int(width) if width else None, int(height) if height else None, K, dist, model,
                               figures.camera_colour(i))
    return out


def _capture_ids(inputs: ReportInputs) -> list[str]:
    ids = list(inputs.details.captures) if inputs.details is not None else []
    ids += [c for c in inputs.calibration.captures if c not in ids]
    return ids


def _outlier_keys(details: CalibrationDetails | None) -> set:
    if details is None:
        return set()
    return {(o.capture, o.camera, o.target) for o in details.diagnostics.outliers}


def _angles(details: CalibrationDetails | None, cid: str, mount: str) -> tuple[float, float] | None:
    cap = details.captures.get(cid) if details is not None else None
    return cap.pan_tilt.get(mount) if cap is not None else None


def _capture_cam(details: CalibrationDetails | None, cid: str, cam: str) -> ImageDetails | None:
    return details.image(cid, cam) if details is not None else None


def _rms_over_captures(inputs: ReportInputs, cid: str, cam: str) -> float | None:
    c = _capture_cam(inputs.details, cid, cam)
    if c is not None and c.used and c.rms_px is not None:
        return _num(c.rms_px)
    r = inputs.calibration.captures.get(cid, {}).get(cam)
    return _num(r.rms_px) if r is not None else None


@dataclass
class Page:
    """Everything both outputs need, computed once."""

    inputs: ReportInputs
    cameras: dict
    capture_ids: list
    outliers: set
    warnings: list
    verdict: str
    pose_header: list
    pose_rows: list          # [(camera, [formatted cells: (value, sigma)])]
    scene: figures.Scene
    images_used: int = 0
    images_total: int = 0


def _pose_cells(cal, name: str) -> tuple[list, str]:
    """[(value, sigma)] for x, y, z, roll, pitch, yaw and a note on what pose is shown."""
    cam = cal.cameras[name]
    note = ""
    if cam.mount == "body":
        T = cam.T_body_cam
    elif cam.mount in cal.pan_tilts:
        T = cal.T_body_cam(name, 0.0, 0.0)
        note = f"on '{cam.mount}', shown at pan 0, tilt 0"
    else:
        T = None
    sig = cam.sigma or {}
    if T is None:
        return [(NA, None)] * 6, note
    if cam.mount != "body":
        sig = _chain_sigma(cal, name, 0.0, 0.0)
    xyz, rpy = xyz_rpy_from_T(T)
    cells = [(fmt_m(v), fmt_mm(sig.get(a))) for v, a in zip(xyz, AXES[:3])]
    cells += [(fmt_deg(v), fmt_mrad(sig.get(a))) for v, a in zip(rpy, AXES[3:])]
    return cells, note


def _chain_sigma(cal, name: str, pan_rad: float, tilt_rad: float) -> dict:
    """``{x_m .. yaw_rad}`` of a pan-tilt camera at the angles, from the calibration's chain covariance ({} when the
    calibration has none)."""
    from ..geometry.pose import deviation_dict

    _, cov = cal.pose_cov(name, pan_rad, tilt_rad)
    return {} if cov is None else deviation_dict(np.sqrt(np.clip(np.diag(cov), 0.0, None)))


def _captured_extremes(details, ptu: str) -> list[tuple[str, float, float]]:
    """``[(capture, pan, tilt)]``: the captures at the smallest and largest pan and tilt of ``ptu``, each once."""
    if details is None:
        return []
    angles = [(cid, *c.pan_tilt[ptu]) for cid, c in details.captures.items() if ptu in c.pan_tilt]
    if not angles:
        return []
    picks = [min(angles, key=lambda a: a[1]), max(angles, key=lambda a: a[1]),
             min(angles, key=lambda a: a[2]), max(angles, key=lambda a: a[2])]
    return list(dict.fromkeys(picks))


def _chain_sigma_table(cal, details, ptu: str) -> str:
    """The pan-tilt cameras' per-axis sigma at pan = tilt = 0 and at the captures of extreme pan and tilt."""
    cams = [n for n, c in cal.cameras.items() if c.mount == ptu]
    if not cams or ptu not in cal.pan_tilt_cov:
        return ('<p class="note">No chain covariance in calibration.yaml (written by an older lasercal): the '
                'sigma of the pan-tilt camera is not available; re-run lasercal calibrate.</p>')
    rows = []
    for name in cams:
        for label, pan, tilt in [("pan = tilt = 0", 0.0, 0.0)] + [(f"capture {c}", p, t) for c, p, t in
                                                                   _captured_extremes(details, ptu)]:
            sig = _chain_sigma(cal, name, pan, tilt)
            rows.append(f'<tr class="chain-sigma-row" data-camera="{esc(name)}"><td>{esc(name)}</td>'
                        f'<td>{esc(label)}</td>{_cell(fmt_deg(pan))}{_cell(fmt_deg(tilt))}'
                        + "".join(_cell(fmt_mm(sig.get(a))) for a in AXES[:3])
                        + "".join(_cell(fmt_mrad(sig.get(a))) for a in AXES[3:]) + "</tr>")
    return ('<table class="data chain-sigma"><thead><tr><th>camera</th><th>at</th><th>pan</th><th>tilt</th>'
            '<th>σx</th><th>σy</th><th>σz</th><th>σroll</th><th>σpitch</th><th>σyaw</th></tr></thead><tbody>'
            + "".join(rows) + '</tbody></table><p class="note">One standard deviation of the camera pose per axis '
            '(mm along, mrad about the body axes) from the chain\'s covariance, the scan registration\'s included, '
            'at pan = tilt = 0 and at the captures of smallest and largest pan and tilt: what <code>lasercal pose '
            '--json</code> gives at those angles.</p>')


def build_page(inputs: ReportInputs) -> Page:
    cal, details = inputs.calibration, inputs.details
    cameras = _cameras(inputs)
    capture_ids = _capture_ids(inputs)
    outliers = _outlier_keys(details)
    warnings = list(details.diagnostics.warnings) if details is not None else []

    # verdict: joint RMS per camera, outliers, warnings, images used
    parts = []
    for name in cameras:
        r = cal.cameras.get(name)
        parts.append(f"{name} RMS {fmt_px(r.rms_px) if r is not None else NA}")
    used = total = 0
    for cid in capture_ids:
        for cam in cameras:
            c = _capture_cam(details, cid, cam)
            if c is not None:
                total += 1
                used += c.used
            elif cam in cal.captures.get(cid, {}):
                total += 1
                used += 1
    n_out = len(outliers)
    outl = _plural(n_out, "outlier") if details is not None else "outliers " + NA
    warn = _plural(len(warnings), "warning") if details is not None else "warnings " + NA
    verdict = ", ".join(parts + [outl, warn]) + (f"; {used} of {_plural(total, 'image')} used" if total else "")

    header = ["camera", "mount", "x", "y", "z", "roll", "pitch", "yaw", "RMS", "captures"]
    rows = []
    for name in cal.cameras:
        cells, _ = _pose_cells(cal, name)
        n_caps = sum(1 for cid in cal.captures if name in cal.captures[cid])
        rows.append((name, cells, fmt_px(cal.cameras[name].rms_px), n_caps))
    return Page(inputs, cameras, capture_ids, outliers, warnings, verdict, header, rows, _scene(inputs, cameras),
                used, total)


def _scene(inputs: ReportInputs, cameras: dict) -> figures.Scene:
    cal, details, robot = inputs.calibration, inputs.details, inputs.robot
    scene = figures.Scene()
    if details is not None:
        if len(details.scan.scanners_body):
            scene.scanners = np.asarray(details.scan.scanners_body, float).reshape(-1, 3)
        for tid, t in details.targets.items():
            scene.targets[tid] = (np.asarray(t.xyz_body, float), t.kind)
        for fid, f in details.scan.fiducials.items():
            scene.fiducials[fid] = np.asarray(f.xyz_body, float)
    if robot is not None:
        for f in robot.fiducials:
            if f.id not in scene.fiducials:
                scene.unmatched_fiducials[f.id] = np.asarray(f.xyz_m, float)
    for name, info in cameras.items():
        res = cal.cameras.get(name)
        if res is None:
            continue
        size = (info.width, info.height) if info.width and info.height else None
        if res.mount == "body":
            scene.cameras.append(figures.CameraView(name, res.T_body_cam, info.K, size, info.colour, name))
            continue
        poses = []
        for cid in inputs.calibration.captures:
            a = _angles(details, cid, res.mount)
            if a is not None and res.mount in cal.pan_tilts and name in cal.captures[cid]:
                poses.append(cal.T_body_cam(name, *a))
            elif name in cal.captures[cid]:
                poses.append(cal.captures[cid][name].T_body_cam)
        if not poses and res.mount in cal.pan_tilts:
            poses = [cal.T_body_cam(name, 0.0, 0.0)]
        for T in poses:
            scene.cameras.append(figures.CameraView(name, T, info.K, size, info.colour,
                                                    f"{name} (at each capture's pan-tilt)"))
    return scene


# --- sections ----------------------------------------------------------------------------------------------------

# Column headings of numbers: right-aligned like their cells.
NUMERIC_HEADINGS = ("x", "y", "z", "roll", "pitch", "yaw", "RMS", "captures", "pan / tilt (rad)",
                    "matched / detections", "worst", "outliers", "pose vs joint |Δt|", "|Δrot|", "residual",
                    "scan points", "leave-one-out", "pan", "tilt", "n")


def _section(sid: str, body: str) -> str:
    title = dict(SECTIONS)[sid]
    for h in NUMERIC_HEADINGS:
        body = body.replace(f"<th>{esc(h)}</th>", f'<th class="num">{esc(h)}</th>')
    return f'<section id="{sid}">\n<h2 id="h-{sid}">{esc(title)}</h2>\n{body}\n</section>\n'


def _kv(rows) -> str:
    out = ['<table class="kv">']
    for k, v in rows:
        out.append(f"<tr><th>{esc(k)}</th><td>{v}</td></tr>")
    out.append("</table>")
    return "\n".join(out)


def _summary(page: Page) -> str:
    cal, details = page.inputs.calibration, page.inputs.details
    gen = cal.generated or {}
    cards = []
    for name, info in page.cameras.items():
        r = cal.cameras.get(name)
        cards.append(f'<div class="card" style="border-top-color:{info.colour}"><div class="big">'
                     f'{esc(fmt_px(r.rms_px) if r else NA)}</div><div>{esc(name)} RMS reprojection error'
                     f'</div></div>')
    cards.append(f'<div class="card"><div class="big">{len(page.outliers) if details is not None else "n/a"}'
                 f'</div><div>outliers</div></div>')
    cards.append(f'<div class="card"><div class="big">{len(page.warnings) if details is not None else "n/a"}'
                 f'</div><div>warnings</div></div>')
    cards.append(f'<div class="card"><div class="big">{esc(fmt_mm(cal.T_body_scan_rms_m))}</div>'
                 f'<div>scan registration RMS at the fiducials</div></div>')
    if page.images_total:
        cards.append(f'<div class="card"><div class="big">{page.images_used}/{page.images_total}</div>'
                     f'<div>images used</div></div>')
    prov = details.provenance if details is not None else None
    rows = [("robot", esc(cal.robot) + f" (body frame <code>{esc(cal.body_frame)}</code>)"),
            ("session", esc(details.session) if details is not None else _na()),
            ("calibrated", esc(str((prov.time if prov else None) or gen.get("time") or NA))),
            ("lasercal", esc(str((prov.lasercal_version if prov else None) or gen.get("lasercal_version") or NA))),
            ("report written", esc(_now()) + f" by lasercal {esc(__version__)}")]
    notes = "".join(f'<p class="warn">{esc(n)}</p>' for n in page.inputs.notes)
    warn = ""
    if page.warnings:
        warn = ('<p class="warn">' + esc(page.warnings[0]) +
                (f' (and {len(page.warnings) - 1} more, see <a href="#diagnostics">warnings</a>)'
                 if len(page.warnings) > 1 else "") + "</p>")
    return _section("summary", f'<div class="cards">{"".join(cards)}</div>\n{_kv(rows)}\n{warn}{notes}')


def _poses(page: Page) -> str:
    cal = page.inputs.calibration
    head = "".join(f"<th>{esc(h)}</th>" for h in ["camera", "mount", "x", "y", "z", "roll", "pitch", "yaw",
                                                     "RMS", "captures"])
    rows = []
    for name, cells, rms, n_caps in page.pose_rows:
        _, note = _pose_cells(cal, name)
        colour = page.cameras[name].colour if name in page.cameras else "#888"
        cam = cal.cameras[name]
        label = (f'<td class="name"><span class="dot" style="background:{colour}"></span>{esc(name)}'
                 f'<div class="sub">{esc(cam.frame)}{(" · " + esc(note)) if note else ""}</div></td>')
        rows.append(f'<tr class="pose-row" data-camera="{esc(name)}">{label}{_td(cam.mount)}'
                    + "".join(_cell(v, s) for v, s in cells) + _cell(rms) + f'<td class="num">{n_caps}</td></tr>')
    table = (f'<table class="data" id="pose-table"><thead><tr>{head}</tr></thead><tbody>{"".join(rows)}</tbody>'
             "</table>")
    expl = ('<p class="note">T_body_cam of each camera: position of the optical centre in the body frame '
            f'<code>{esc(cal.body_frame)}</code> (metres) and orientation as URDF roll-pitch-yaw (fixed axes x, y, z; '
            'degrees). ± is one standard deviation per axis: millimetres along, milliradians about the body axes '
            '(FORMATS.md). RMS: reprojection error over all captures.</p>')
    # pan-tilt chains
    chain_html = []
    for pname, chain in cal.pan_tilts.items():
        rows = []
        for k in ("T_body_pan", "T_pan_tilt", "T_tilt_cam"):
            xyz, rpy = xyz_rpy_from_T(getattr(chain, k))
            rows.append(f"<tr><td><code>{k}</code></td>" + "".join(_cell(fmt_m(v)) for v in xyz)
                        + "".join(_cell(fmt_deg(v)) for v in rpy) + "</tr>")
        chain_html.append(
            f'<h3>Pan-tilt unit <code>{esc(pname)}</code></h3><p class="note">T_body_cam(pan, tilt) = T_body_pan · '
            'Rz(pan) · T_pan_tilt · Ry(tilt) · T_tilt_cam, angles as the unit reports them.</p>'
            '<table class="data chain"><thead><tr><th>link</th><th>x</th><th>y</th><th>z</th><th>roll</th>'
            f'<th>pitch</th><th>yaw</th></tr></thead><tbody>{"".join(rows)}</tbody></table>'
            + _chain_sigma_table(cal, page.inputs.details, pname))
    # intrinsics
    irows = []
    for name, info in page.cameras.items():
        K = info.K
        f = (f"{K[0, 0]:.2f} / {K[1, 1]:.2f}" if K is not None else None)
        c = (f"{K[0, 2]:.2f} / {K[1, 2]:.2f}" if K is not None else None)
        size = f"{info.width} × {info.height}" if info.width else None
        dist = (", ".join(f"{v:.4g}" for v in info.dist) if info.dist else None)
        irows.append(f"<tr><td>{esc(name)}</td>{_td(info.modality)}{_td(size)}{_td(f and f + ' px')}"
                     f"{_td(c and c + ' px')}{_td(info.distortion_model)}{_td(dist, 'mono')}</tr>")
    intr = ('<h3>Intrinsics (as used, not estimated here)</h3><table class="data"><thead><tr><th>camera</th>'
            '<th>modality</th><th>image</th><th>fx / fy</th><th>cx / cy</th><th>model</th><th>distortion</th></tr>'
            f'</thead><tbody>{"".join(irows)}</tbody></table>')
    return _section("poses", table + expl + "".join(chain_html) + intr)


def _capture_rows(page: Page) -> tuple[str, dict]:
    """The per-capture table and {camera: [rms per capture]} for the bar chart."""
    cal, details = page.inputs.calibration, page.inputs.details
    rms_series = {name: [] for name in page.cameras}
    rows = []
    for cid in page.capture_ids:
        for name, info in page.cameras.items():
            c = _capture_cam(details, cid, name)
            r = cal.captures.get(cid, {}).get(name)
            rms_series[name].append(_rms_over_captures(page.inputs, cid, name))
            if c is None and r is None:
                continue
            status = c.status if c is not None else "ok"
            reason = c.reason if c is not None else None
            dets = c.detections if c is not None else ()
            matched = sum(1 for d in dets if d.target is not None)
            res = c.residuals_px if c is not None else {}
            norms = [math.hypot(*v) for v in res.values()]
            n_out = sum(1 for t in res if (cid, name, t) in page.outliers)
            a = _angles(details, cid, info.mount) if info.mount != "body" else None
            angles = f"{a[0]:+.4f} / {a[1]:+.4f}" if a else ("fixed" if info.mount == "body" else NA)
            dev_t = dev_r = NA
            if r is not None:
                try:
                    T_joint = cal.T_body_cam(name, *(a or (0.0, 0.0)))
                    if info.mount == "body" or a is not None:
                        d = deviation(r.T_body_cam, T_joint)
                        dev_t, dev_r = fmt_mm(np.linalg.norm(d[:3])), fmt_mrad(np.linalg.norm(d[3:]))
                except Exception:
                    pass
            cls = "skipped" if status != "ok" else ("has-outlier" if n_out else "")
            det_txt = f"{matched} / {len(dets)}" if c is not None else (f"{r.n_points} used" if r else NA)
            rms = _rms_over_captures(page.inputs, cid, name)
            rows.append(
                f'<tr class="{cls}"><td>{esc(cid)}</td><td>{esc(name)}</td>'
                f'<td>{esc(status)}{(": " + esc(str(reason))) if reason else ""}</td><td class="num">{esc(angles)}</td>'
                f'<td class="num">{esc(det_txt)}</td>{_cell(fmt_px(rms))}'
                f'{_cell(fmt_px(max(norms)) if norms else NA)}<td class="num">{n_out}</td>{_cell(dev_t)}'
                f'{_cell(dev_r)}</tr>')
    table = ('<table class="data" id="capture-table"><thead><tr><th>capture</th><th>camera</th><th>status</th>'
             '<th>pan / tilt (rad)</th><th>matched / detections</th><th>RMS</th><th>worst</th><th>outliers</th>'
             '<th>pose vs joint |Δt|</th><th>|Δrot|</th></tr></thead><tbody>' + "".join(rows) + "</tbody></table>"
             '<p class="note">pose vs joint: this capture\'s own estimate against the joint calibration at the '
             'capture\'s pan-tilt angles (translation mm, rotation mrad).</p>')
    return table, rms_series


def _residuals(page: Page) -> str:
    cal, details = page.inputs.calibration, page.inputs.details
    table, series = _capture_rows(page)
    parts = []
    if page.capture_ids:
        joint = {n: _num(cal.cameras[n].rms_px) if n in cal.cameras else None for n in page.cameras}
        png = figures.rms_per_capture_png(page.capture_ids, series, joint)
        parts.append(f'<figure>{_img(png, "RMS reprojection error per capture")}</figure>')
    parts.append(table)
    for name, info in page.cameras.items():
        uv, res, bad, sig = [], [], [], []
        for cid in page.capture_ids:
            c = _capture_cam(details, cid, name)
            if c is None or not c.used:
                continue
            det_uv = {d.target: d for d in c.detections if d.target is not None}
            for tid, r in c.residuals_px.items():
                d = det_uv.get(tid)
                if d is None:
                    continue
                uv.append(list(d.uv))
                res.append(list(r))
                bad.append((cid, name, tid) in page.outliers)
                if len(d.sigma_px):
                    sig.append(float(np.mean(d.sigma_px)))
        if not uv:
            parts.append(f"<h3>{esc(name)}</h3><p>{_na('residuals over the image not available')}</p>")
            continue
        w = info.width or int(max(u for u, _ in uv) + 1)
        h = info.height or int(max(v for _, v in uv) + 1)
        png = figures.residual_png(name, w, h, uv, res, bad, float(np.median(sig)) if sig else None)
        n_caps = sum(1 for cid in page.capture_ids if _capture_cam(details, cid, name))
        title = f"{name}: {_plural(len(uv), 'residual')} over {_plural(n_caps, 'capture')}"
        parts.append(f"<h3>{esc(title)}</h3><figure>{_img(png, 'residuals of ' + name)}</figure>")
    return _section("residuals", "\n".join(parts))


def _shot(page: Page, cid: str, name: str) -> str:
    """One annotated image of the images section, as a <figure>."""
    c = _capture_cam(page.inputs.details, cid, name)
    image, status, dets = c.image, c.status, c.detections
    marks = figures.Marks(
        detections=[(list(d.uv), d.target, (cid, name, d.target) in page.outliers) for d in dets],
        reprojected={t: list(uv) for t, uv in c.reprojected.items()},
        residuals={t: list(r) for t, r in c.residuals_px.items()})
    matched = sum(1 for d in dets if d.target is not None)
    info = page.cameras[name]
    a = _angles(page.inputs.details, cid, info.mount) if info.mount != "body" else None
    where = f" · pan {a[0]:+.4f}, tilt {a[1]:+.4f} rad" if a else ""
    cap = (f"<b>{esc(cid)} · {esc(name)}</b>{esc(where)} — {matched} of {_plural(len(dets), 'detection')} matched, "
           f"RMS {esc(fmt_px(c.rms_px))}")
    if not c.used:
        cap = (f"<b>{esc(cid)} · {esc(name)}</b> — <span class='bad'>{esc(status)}</span>: "
               f"{esc(str(c.reason or 'no reason given'))}")
        marks = figures.Marks()
    own = bool(image) and str(Path(image).resolve()) in page.inputs.own_images
    if not image:
        body = f'<div class="placeholder">{_na("no image")}</div>'
    elif not Path(image).is_file():
        body = f'<div class="placeholder">{esc("image not found: " + str(image))}</div>'
    elif not own:
        body = (f'<div class="placeholder">{esc("not shown: " + str(image)[:200] + " is not an image of the session")}'
                '</div>')
    else:
        try:
            body = _img(figures.annotated_image_png(image, marks), f"{cid} {name}", "shot")
        except Exception as exc:  # unreadable image: say so, keep the report
            body = f'<div class="placeholder">{esc(f"cannot draw {image}: {str(exc)[:200]}")}</div>'
    return (f'<figure class="shot{" skipped" if not c.used else ""}" data-capture="{esc(cid)}" '
            f'data-camera="{esc(name)}">{body}<figcaption>{cap}</figcaption></figure>')


def _images(page: Page) -> str:
    details = page.inputs.details
    legend = ('<p class="legend"><span style="color:#3cc83c">◯ detection matched to a target</span> '
              '<span style="color:#ff3cff">✚ scan target reprojected with the calibration</span> '
              f'<span style="color:#e6c800">— residual × {figures.RESIDUAL_GAIN:g}</span> '
              '<span style="color:#ff2828">◯ outlier</span> '
              '<span style="color:#ff9600">◯ ? detection matched to no target</span></p>')
    if details is None or not details.captures:
        return _section("images", _na("detections and images not available (no calibration_details.json captures)"))
    blocks = []
    for name in page.cameras:
        figs = [_shot(page, cid, name) for cid in page.capture_ids if _capture_cam(details, cid, name) is not None]
        if figs:
            blocks.append(f'<div class="camera-images" id="images-{esc(name)}"><h3>{esc(name)}: '
                          f'{_plural(len(figs), "image")}</h3><div class="grid">{"".join(figs)}</div></div>')
    return _section("images", legend + "\n".join(blocks))


def _scene_section(page: Page) -> str:
    cal = page.inputs.calibration
    sc = page.scene
    if not (len(sc.scanners) or sc.targets or sc.fiducials or sc.cameras):
        return _section("scene", _na())
    png = figures.scene_png(sc, cal.body_frame)
    missing = []
    if not len(sc.scanners):
        missing.append("scanner origins")
    if not sc.targets:
        missing.append("targets")
    if not sc.fiducials:
        missing.append("fiducials")
    note = (f'<p class="note">{esc(", ".join(missing))}: not available.</p>' if missing else "")
    return _section("scene", f'<figure>{_img(png, "top view of the scene")}</figure>{note}'
                    '<p class="note">Frustums are drawn with the calibrated poses (the pan-tilt camera at every '
                    'capture\'s angles) out to 90 % of the median target distance.</p>')


def _scan(page: Page) -> str:
    cal, details = page.inputs.calibration, page.inputs.details
    scan = details.scan if details is not None else None
    sig = scan.T_body_scan_sigma_at_fiducials if scan is not None else {}
    xyz, rpy = xyz_rpy_from_T(cal.T_body_scan)
    pts = scan.points if scan is not None else None
    n_stations = len(scan.scanners_body) if scan is not None else 0
    rows = [("scan file", esc(scan.file) if scan is not None else _na()),
            ("points", f"{int(pts):,}" if pts is not None else _na()),
            ("RMS at the fiducials", esc(fmt_mm(cal.T_body_scan_rms_m))),
            ("scanner stations", str(n_stations) if n_stations else _na())]
    pose = ('<table class="data" id="scan-pose"><thead><tr><th></th><th>x</th><th>y</th><th>z</th><th>roll</th>'
            '<th>pitch</th><th>yaw</th></tr></thead><tbody><tr><td><code>T_body_scan</code></td>'
            + "".join(_cell(fmt_m(v, 4), fmt_mm(sig.get(a)) if sig else NA) for v, a in zip(xyz, AXES[:3]))
            + "".join(_cell(fmt_deg(v, 4), fmt_mrad(sig.get(a), 3) if sig else NA) for v, a in zip(rpy, AXES[3:]))
            + '</tr></tbody></table><p class="note">± at the fiducials: the registration\'s per-axis sigma '
            'where the robot is (a georeferenced origin far away would make the sigma of the origin meaningless).'
            '</p>')
    frows = []
    for fid_id, f in (scan.fiducials if scan is not None else {}).items():
        frows.append(f"<tr><td>{esc(fid_id)}</td>" + "".join(_cell(fmt_m(v, 4)) for v in f.xyz_body) +
                     _cell(fmt_mm(f.residual_m)) + "<td>matched</td></tr>")
    for u in (scan.unmatched_fiducials if scan is not None else ()):
        frows.append(f'<tr class="skipped"><td>{esc(u)}</td>' + _cell(NA) * 4 +
                     '<td class="bad">not found in the scan</td></tr>')
    fid_html = ('<h3>Fiducials</h3><table class="data" id="fiducial-table"><thead><tr><th>id</th><th>x</th>'
                '<th>y</th><th>z</th><th>residual</th><th></th></tr></thead><tbody>' + "".join(frows) +
                "</tbody></table>") if frows else f"<h3>Fiducials</h3><p>{_na()}</p>"
    targets = details.targets if details is not None else {}
    loo = details.diagnostics.loo_px if details is not None else {}
    seen = {}
    for cid in page.capture_ids:
        for name in page.cameras:
            c = _capture_cam(details, cid, name)
            for t in (c.residuals_px if c is not None else {}):
                seen.setdefault(t, set()).add(name)
    trows = []
    for tid, t in targets.items():
        xyz_cells = "".join(_cell(fmt_m(v, 4), fmt_mm(t.sigma_m[k])) for k, v in enumerate(t.xyz_body))
        trows.append(f"<tr><td>{esc(tid)}</td>{_td(t.kind)}{xyz_cells}"
                     f"<td class='num'>{t.n_points}</td>{_cell(fmt_px(loo.get(tid)))}"
                     f"<td>{esc(', '.join(sorted(seen.get(tid, []))) or '—')}</td></tr>")
    tgt_html = ('<h3>Scene targets</h3><table class="data" id="target-table"><thead><tr><th>id</th><th>kind</th>'
                '<th>x</th><th>y</th><th>z</th><th>scan points</th><th>leave-one-out</th><th>seen by</th></tr></thead>'
                '<tbody>' + "".join(trows) + '</tbody></table><p class="note">Target centres in the body frame '
                '± their scan-fit sigma; leave-one-out: reprojection error of the target when the calibration is '
                'solved without it.</p>') if trows else f"<h3>Scene targets</h3><p>{_na()}</p>"
    return _section("scan", _kv(rows) + pose + fid_html + tgt_html)


def _repeatability(page: Page) -> str:
    blocks = list(page.inputs.repeatability.items())
    if not blocks:
        why = "repeatability not available: the session has no repeated positions, or it was not measured"
        return _section("repeatability", f"<p>{_na(why)}</p>")
    parts = []
    for camera, groups in blocks:
        groups = [g for g in groups if isinstance(g, dict)]
        parts.append(f'<figure>{_img(figures.repeatability_png(groups, camera), "repeatability")}</figure>')
        head = "".join(f"<th>{a.split('_')[0]}</th>" for a in AXES)
        rows = []
        for g in groups:
            std = g.get("std") or {}
            mx = g.get("max_abs") or {}
            cells = "".join(_cell((fmt_mm if a.endswith("_m") else fmt_mrad)(std.get(a), 3),
                                  None if a not in mx else "max " + (fmt_mm if a.endswith("_m") else fmt_mrad)(
                                      mx.get(a), 3)).replace("± max", "max")
                            for a in AXES)
            rows.append(f"<tr><td class='num'>{esc(fmt_rad(g.get('pan_rad')))}</td>"
                        f"<td class='num'>{esc(fmt_rad(g.get('tilt_rad')))}</td>"
                        f"<td class='num'>{esc(str(g.get('n', NA)))}</td>{cells}</tr>")
        parts.append(f'<table class="data repeat"><thead><tr><th>pan</th><th>tilt</th><th>n</th>{head}</tr>'
                     f'</thead><tbody>{"".join(rows)}</tbody></table><p class="note">Standard deviation of the '
                     f'per-capture pose{" of " + esc(camera) if camera else ""} at each commanded position, with '
                     'the largest deviation from the mean under it (mm along, mrad about the body axes).</p>')
    return _section("repeatability", "\n".join(parts))


def _diagnostics(page: Page) -> str:
    details = page.inputs.details
    if details is None:
        return _section("diagnostics", f"<p>{_na('diagnostics not available')}</p>" +
                        "".join(f'<p class="warn">{esc(n)}</p>' for n in page.inputs.notes))
    diag, joint = details.diagnostics, details.joint
    warn = ("<h3>Warnings</h3><ul class='warnings'>" + "".join(f"<li>{esc(w)}</li>" for w in page.warnings)
            + "</ul>") if page.warnings else "<h3>Warnings</h3><p>none</p>"
    rows = "".join(f"<tr><td>{esc(o.capture)}</td><td>{esc(o.camera)}</td>"
                   f"<td>{esc(o.target)}</td>{_cell(fmt_px(o.residual_px))}</tr>" for o in diag.outliers)
    out_html = ('<h3>Outliers (left out of the solve)</h3><table class="data" id="outlier-table"><thead><tr>'
                '<th>capture</th><th>camera</th><th>target</th><th>residual</th></tr></thead><tbody>'
                f'{rows}</tbody></table>') if rows else "<h3>Outliers</h3><p>none</p>"
    extra = []
    if diag.skipped:
        rows = "".join(f"<tr><td>{esc(k.capture)}</td><td>{esc(k.camera)}</td><td>{esc(k.reason)}</td></tr>"
                       for k in diag.skipped)
        extra.append(f'<h3>Skipped images ({len(diag.skipped)})</h3><table class="data" id="skipped-table"><thead>'
                     f'<tr><th>capture</th><th>camera</th><th>reason</th></tr></thead><tbody>{rows}</tbody></table>')
    if diag.degeneracy:
        extra.append("<h3>Poorly determined</h3><ul class='warnings'>" + "".join(
            f"<li><b>{esc(d.subject)}</b>: {esc(d.message or d.code)}</li>" for d in diag.degeneracy) + "</ul>")
    facts = []
    if diag.chi2_reduced is not None:
        facts.append(("reduced chi-square", f"{diag.chi2_reduced:.3g} (about 1 when the detection sigmas are right)"))
    facts.append(("observations / parameters", f"{joint.n_observations} / {joint.n_params}"))
    for cam, pc in joint.per_camera.items():
        facts.append((f"{cam}", f"RMS {fmt_px(pc.rms_px)}, worst {fmt_px(pc.worst_px)}, "
                                f"{pc.n_points} points, {pc.n_outliers} outliers"))
    extra.append("<h3>Joint solve</h3>" + _kv([(k, esc(v)) for k, v in facts]))
    return _section("diagnostics", warn + out_html + "".join(extra) +
                    "".join(f'<p class="warn">{esc(n)}</p>' for n in page.inputs.notes))


def _provenance(page: Page) -> str:
    cal, details = page.inputs.calibration, page.inputs.details
    prov = details.provenance if details is not None else None
    gen = cal.generated or {}
    command = (prov.command if prov else None) or gen.get("command")
    out_dir = page.inputs.out_dir.resolve()
    rows = [("calibration", esc(str(out_dir / CALIBRATION_NAME))),
            ("details", esc(str(out_dir / DETAILS_NAME)) if details is not None else _na()),
            ("session", esc(details.session) if details is not None else _na()),
            ("robot", esc(details.robot_file) if details is not None else _na()),
            ("time", esc(str((prov.time if prov else None) or gen.get("time") or NA))),
            ("lasercal", esc(str((prov.lasercal_version if prov else None) or gen.get("lasercal_version") or NA)))]
    cmd = (f'<pre class="command" id="command">{esc(command)}</pre>' if command
           else f"<p>{_na('command not available')}</p>")
    inputs = prov.inputs if prov else {}
    if inputs:
        ih = ('<h3>Input hashes</h3><table class="data hashes" id="input-hashes"><thead><tr><th>input</th>'
              '<th>SHA-256</th></tr></thead><tbody>' + "".join(
                  f"<tr><td>{esc(str(k))}</td><td class='mono'>{esc(str(v))}</td></tr>" for k, v in inputs.items())
              + "</tbody></table>")
    else:
        ih = f"<h3>Input hashes</h3><p>{_na()}</p>"
    return _section("provenance", "<h3>Command</h3>" + cmd + _kv(rows) + ih)


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).replace(tzinfo=None).isoformat(timespec="seconds") + "Z"


CSS = """
:root { --ink:#1d2733; --muted:#667085; --line:#d8dee6; --accent:#1f4e79; --bad:#c0392b; --warn:#9a6700; }
* { box-sizing: border-box; }
body { margin:0; font:15px/1.45 -apple-system, "Segoe UI", "DejaVu Sans", Helvetica, Arial, sans-serif;
       color:var(--ink); background:#f4f6f9; }
header { background:var(--accent); color:#fff; padding:22px 32px 14px; }
header h1 { margin:0 0 6px; font-size:26px; font-weight:600; }
header .verdict { font-size:17px; margin:0 0 10px; }
nav { display:flex; flex-wrap:wrap; gap:6px; }
nav a { color:#fff; background:rgba(255,255,255,.14); padding:3px 10px; border-radius:12px; text-decoration:none;
        font-size:13px; }
main { max-width:1340px; margin:0 auto; padding:8px 24px 40px; }
section { background:#fff; border:1px solid var(--line); border-radius:8px; padding:6px 22px 18px; margin:18px 0; }
h2 { font-size:21px; color:var(--accent); border-bottom:2px solid var(--line); padding-bottom:6px; }
h3 { font-size:16px; margin:18px 0 8px; }
table { border-collapse:collapse; margin:6px 0 8px; }
table.data { width:100%; font-size:13.5px; }
table.data th { background:#e8eef5; text-align:left; padding:6px 8px; border-bottom:1px solid var(--line);
                white-space:nowrap; }
table.data th.num { text-align:right; }
table.data td { padding:5px 8px; border-bottom:1px solid #edf0f3; vertical-align:top; }
table.data tbody tr:nth-child(even) { background:#fafbfc; }
td.num { text-align:right; font-variant-numeric:tabular-nums; white-space:nowrap; }
td .v { display:block; }
td .s { display:block; color:var(--muted); font-size:12px; }
td.name { font-weight:600; }
td .sub { font-weight:400; color:var(--muted); font-size:12px; }
.dot { display:inline-block; width:10px; height:10px; border-radius:50%; margin-right:6px; }
table.kv th { text-align:left; color:var(--muted); font-weight:500; padding:3px 18px 3px 0; vertical-align:top; }
table.kv td { padding:3px 0; }
.cards { display:flex; flex-wrap:wrap; gap:12px; margin:10px 0 14px; }
.card { border:1px solid var(--line); border-top:4px solid var(--accent); border-radius:6px; padding:8px 14px;
        min-width:150px; color:var(--muted); font-size:13px; }
.card .big { font-size:24px; color:var(--ink); font-weight:600; }
.na { color:var(--muted); font-style:italic; }
.note { color:var(--muted); font-size:13px; margin:4px 0 10px; }
.warn { color:var(--warn); background:#fff8e6; border-left:4px solid #e8b339; padding:6px 10px; }
.bad { color:var(--bad); font-weight:600; }
tr.skipped td { color:var(--muted); }
tr.has-outlier td:first-child { border-left:3px solid var(--bad); }
ul.warnings li { color:var(--warn); margin:3px 0; }
figure { margin:10px 0; }
img.fig { max-width:100%; height:auto; border:1px solid var(--line); border-radius:4px; }
.grid { display:grid; grid-template-columns:repeat(auto-fill, minmax(600px, 1fr)); gap:14px; }
figure.shot { margin:0; background:#fafbfc; border:1px solid var(--line); border-radius:6px; padding:6px; }
figure.shot img { width:100%; height:auto; display:block; border-radius:3px; }
figure.shot.skipped img { opacity:.55; }
figcaption { font-size:13px; padding:5px 2px 0; }
.placeholder { padding:40px; text-align:center; color:var(--muted); background:#eef1f4; border-radius:4px; }
.legend span { margin-right:18px; font-weight:600; font-size:13px; text-shadow:0 0 1px #0004; }
.camera-images h3 { margin-top:22px; }
pre.command { background:#101820; color:#e6edf3; padding:10px 14px; border-radius:6px; white-space:pre-wrap;
              word-break:break-all; font-size:13px; }
code, .mono { font-family:"DejaVu Sans Mono", Menlo, Consolas, monospace; font-size:12.5px; }
table.hashes td.mono { word-break:break-all; }
footer { color:var(--muted); font-size:12px; text-align:center; padding:10px; }
"""


def _history_sections(page: Page) -> str:
    """The thermal model and verify sections, drawn by their own modules from OUT/history (colorize, verify)."""
    from .thermal_model import thermal_model_section
    from .verify_fig import verify_section

    out = page.inputs.out_dir
    return _section("thermal_model", thermal_model_section(out)) + _section("verify", verify_section(out))


def render_html(page: Page) -> str:
    cal = page.inputs.calibration
    nav = "".join(f'<a href="#{sid}">{esc(title)}</a>' for sid, title in SECTIONS)
    body = "".join([_summary(page), _poses(page), _residuals(page), _images(page), _scene_section(page),
                    _scan(page), _repeatability(page), _history_sections(page), _diagnostics(page),
                    _provenance(page)])
    title = f"lasercal calibration report: {cal.robot}"
    return (f'<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n<title>{esc(title)}</title>\n'
            f'<meta name="generator" content="lasercal {esc(__version__)}">\n<style>{CSS}</style>\n</head>\n<body>\n'
            f'<header><h1>{esc(title)}</h1><p class="verdict" id="verdict">{esc(page.verdict)}</p>'
            f'<nav>{nav}</nav></header>\n<main>\n{body}</main>\n<footer>written {esc(_now())} by lasercal '
            f'{esc(__version__)} from {esc(str(page.inputs.out_dir.resolve()))}</footer>\n</body>\n</html>\n')


def render_summary_png(page: Page) -> bytes:
    cal, details = page.inputs.calibration, page.inputs.details
    rows = []
    for name, cells, rms, n_caps in page.pose_rows:
        note = "" if cal.cameras[name].mount == "body" else " (pan 0, tilt 0)"
        rows.append([name + note] + [v if s is None else f"{v}\n± {s}" for v, s in cells] + [rms, str(n_caps)])
    header = ["camera", "x", "y", "z", "roll", "pitch", "yaw", "RMS", "captures"]
    _, series = _capture_rows(page)
    joint = {n: _num(cal.cameras[n].rms_px) if n in cal.cameras else None for n in page.cameras}
    prov = details.provenance if details is not None else None
    gen = cal.generated or {}
    command = (prov.command if prov else None) or gen.get("command") or ""
    footer = (f"{command}    |    calibrated {(prov.time if prov else None) or gen.get('time') or '?'}, "
              f"lasercal {(prov.lasercal_version if prov else None) or __version__}    |    ± one sigma per axis: "
              "mm along, mrad about the body axes; orientation as URDF roll-pitch-yaw")
    scan = details.scan if details is not None else None
    scan_line = f"scan registration: RMS {fmt_mm(cal.T_body_scan_rms_m)} at the fiducials"
    if scan is not None and (scan.fiducials or scan.unmatched_fiducials):
        n_fid = len(scan.fiducials)
        scan_line += f" ({n_fid} of {n_fid + len(scan.unmatched_fiducials)} found)"
    if scan is not None and scan.points is not None:
        scan_line += f", {scan.points:,} scan points, {len(details.targets)} targets"
    notes = [scan_line] + [f"warning: {w}" for w in page.warnings[:3]]
    if len(page.warnings) > 3:
        notes.append(f"... and {len(page.warnings) - 3} more warnings (see report.html)")
    notes += page.inputs.notes[:2]
    return figures.summary_png(f"lasercal calibration report: {cal.robot}", page.verdict, header, rows,
                               page.capture_ids, series, joint, page.scene, footer, notes)


def write_report(out_dir, extra_dir=None) -> Path:
    """Write ``OUT/report.html`` (self-contained) and ``OUT/report.png`` (one-page summary); returns the HTML path.

    ``extra_dir``: a further folder whose repeatability results are shown (the output folder, when ``out_dir`` is
    a history version being assembled). Raises :class:`InputError` when OUT has no calibration.yaml (see
    :func:`load_report_inputs`).
    """
    from ..model import write_bytes_atomic

    inputs = load_report_inputs(out_dir, extra_dir)
    page = build_page(inputs)
    out_dir = Path(out_dir)
    html_path = write_bytes_atomic(out_dir / REPORT_HTML, render_html(page).encode("utf-8"))
    write_bytes_atomic(out_dir / REPORT_PNG, render_summary_png(page))
    return Path(html_path)
