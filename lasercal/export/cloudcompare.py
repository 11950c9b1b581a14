"""CloudCompare export: the registration as a matrix CloudCompare applies, and what the calibration found, as PLY in
the body frame, to look at over the scan.

``lasercal export CAL --format cloudcompare --out DIR`` writes::

    DIR/T_body_scan.txt    4 lines of 4 numbers: T_body_scan (maps scan-file points into the body frame), as
                           CloudCompare's "Edit > Apply transformation" loads it (and ``-APPLY_TRANS FILE`` on its
                           command line): each row of the matrix on one line, values separated by a space
    DIR/targets.ply        the refined scene targets (body frame, m): x y z, index (the row of targets.csv),
                           sigma_m (largest per-axis standard deviation)
    DIR/targets.csv        id,x,y,z,sx,sy,sz of the same targets (body frame, m)
    DIR/fiducials.ply      the hull fiducials (body coordinates of the robot file) and their registration residual
    DIR/frustums.ply       one pyramid per camera (apex at the optical centre, base the image's corners at
                           FRUSTUM_DEPTH_M along the optical axis), pan-tilt cameras at the given angles and at every
                           capture's own estimate; vertex colours per camera
    DIR/README.txt         how to load them

PLY files are ASCII (x y z double). A georeferenced scan: CloudCompare holds coordinates in float32 after the
"global shift" it proposes on loading (local = file + shift); the matrix maps the FILE's coordinates, so apply
``T_body_scan @ Translation(-shift)`` to the shifted cloud, or decline the shift for a scan in a local frame.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..geometry.pose import transform_points
from . import num, select_cameras

FRUSTUM_DEPTH_M = 1.0
"""Depth of the drawn frustums along the optical axis (a size that reads at robot scale over a scan of a site)."""
CAMERA_COLOURS = ((230, 80, 40), (40, 120, 230), (60, 170, 60), (200, 60, 200), (220, 180, 30), (30, 190, 190))
"""RGB of the cameras' frustums, in the calibration's camera order (then repeated)."""

FILES = ("T_body_scan.txt", "targets.ply", "targets.csv", "fiducials.ply", "frustums.ply", "README.txt")


def matrix_text(T) -> str:
    """4 lines of 4 space-separated numbers (round-trip float64)."""
    T = np.asarray(T, dtype=np.float64)
    return "".join(" ".join(num(v) for v in row) + "\n" for row in T)


def _ply(vertices: list[tuple], vertex_props: list[tuple[str, str]], faces=(), comments=()) -> str:
    """ASCII PLY text: ``vertex_props`` [(type, name)], vertices as tuples of those, faces as vertex index lists."""
    lines = ["ply", "format ascii 1.0", *[f"comment {c}" for c in comments], f"element vertex {len(vertices)}"]
    lines += [f"property {t} {n}" for t, n in vertex_props]
    if faces:
        lines += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
    lines.append("end_header")
    fmt = ["{:d}" if t in ("int", "uchar") else None for t, _ in vertex_props]
    for v in vertices:
        lines.append(" ".join(f.format(int(x)) if f else num(x) for f, x in zip(fmt, v)))
    for face in faces:
        lines.append(" ".join(str(int(i)) for i in (len(face), *face)))
    return "\n".join(lines) + "\n"


def frustum(T_body_cam, K, width: int, height: int, depth_m: float = FRUSTUM_DEPTH_M):
    """(5, 3) vertices (apex, then the image corners at ``depth_m``) in the body frame, and the 4 side faces."""
    K = np.asarray(K, dtype=np.float64)
    corners_px = np.array([[-0.5, -0.5], [width - 0.5, -0.5], [width - 0.5, height - 0.5], [-0.5, height - 0.5]])
    rays = np.column_stack([(corners_px[:, 0] - K[0, 2]) / K[0, 0], (corners_px[:, 1] - K[1, 2]) / K[1, 1],
                            np.ones(4)])
    p_cam = np.vstack([np.zeros(3), depth_m * rays])
    return transform_points(T_body_cam, p_cam), [(0, 1, 2), (0, 2, 3), (0, 3, 4), (0, 4, 1)]


def export_files(cal, details, cameras=None, pan_rad: float = 0.0, tilt_rad: float = 0.0, header_lines=(),
                 details_path=None) -> dict[str, str]:
    """``{file name: text}`` of the folder (see the module docstring). ``details``: the calibration's
    :class:`~lasercal.model.details.CalibrationDetails` (targets, fiducials, intrinsics)."""
    if details is None:
        raise InputError("the CloudCompare export needs the calibration's details (targets, fiducials)",
                         path=str(details_path) if details_path else None,
                         fix="export from an output folder of lasercal calibrate (calibration_details.json beside "
                             "calibration.yaml)")
    comments = [line.replace("\n", " ") for line in header_lines]
    names = select_cameras(cal, cameras)
    files = {"T_body_scan.txt": matrix_text(cal.T_body_scan)}

    ids = list(details.targets)
    rows = [(*np.asarray(t.xyz_body, float), i, float(np.max(t.sigma_m)))
            for i, t in enumerate(details.targets.values())]
    files["targets.ply"] = _ply(rows, [("double", "x"), ("double", "y"), ("double", "z"), ("int", "index"),
                                       ("float", "sigma_m")], comments=[*comments, "scene targets, body frame (m)"])
    files["targets.csv"] = "id,x,y,z,sx,sy,sz\n" + "".join(
        f"{tid}," + ",".join(num(v) for v in (*t.xyz_body, *t.sigma_m)) + "\n" for tid, t in details.targets.items())
    fids = [(*np.asarray(f.xyz_body, float), i, float(f.residual_m))
            for i, f in enumerate(details.scan.fiducials.values())]
    files["fiducials.ply"] = _ply(fids, [("double", "x"), ("double", "y"), ("double", "z"), ("int", "index"),
                                         ("float", "residual_m")],
                                  comments=[*comments, "fiducials (" + " ".join(details.scan.fiducials)
                                            + "), body frame (m)"])

    vertices, faces, labels = [], [], []
    for k, cam in enumerate(names):
        if cam not in details.cameras:
            continue
        cd = details.cameras[cam]
        colour = CAMERA_COLOURS[k % len(CAMERA_COLOURS)]
        poses = [("calibrated", cal.T_body_cam(cam, pan_rad, tilt_rad))]
        if cal.cameras[cam].mount != "body":
            poses += [(f"capture {cid}", c[cam].T_body_cam) for cid, c in cal.captures.items() if cam in c]
        for label, T in poses:
            v, f = frustum(T, cd.K, cd.width, cd.height)
            base = len(vertices)
            vertices += [(*p, *colour) for p in v]
            faces += [[base + i for i in face] for face in f]
            labels.append(f"{cam} {label}")
    files["frustums.ply"] = _ply(vertices, [("double", "x"), ("double", "y"), ("double", "z"), ("uchar", "red"),
                                            ("uchar", "green"), ("uchar", "blue")], faces,
                                 comments=[*comments,
                                           f"camera frustums, body frame (m), depth {num(FRUSTUM_DEPTH_M)} m",
                                           *[f"frustum {i}: {lab}" for i, lab in enumerate(labels)]])
    where = [f"pan-tilt cameras at pan {num(pan_rad)} rad, tilt {num(tilt_rad)} rad and at each capture"] if any(
        cal.cameras[c].mount != "body" for c in names) else []
    files["README.txt"] = "\n".join([
        *header_lines, "",
        f"CloudCompare export of the calibration of robot '{cal.robot}' (body frame {cal.body_frame}).",
        "1. Open the scan, select it, Edit > Apply transformation, 'Load' T_body_scan.txt (each row of the 4x4",
        "   matrix on one line): the scan is then in the body frame. Command line: CloudCompare -O SCAN",
        "   -APPLY_TRANS T_body_scan.txt",
        "   A georeferenced scan loaded with a global shift s (local = file + s): apply T_body_scan @ Translation(-s).",
        "2. Open targets.ply, fiducials.ply (points) and frustums.ply (a mesh): they are in the body frame already.",
        f"   targets.csv names the targets (row = the 'index' scalar field); {len(ids)} targets, "
        f"{len(fids)} fiducials, {len(labels)} frustums" + (f" ({where[0]})" if where else "") + ".",
        ""])
    return files
