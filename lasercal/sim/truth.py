"""Read a simulated session's ground truth (``truth.yaml``) back as lasercal records, for tests and benchmarks:
the right calibration (:func:`calibration_from_truth`) and the scene (:func:`scene_from_truth`)."""

from __future__ import annotations

from pathlib import Path


from ..geometry.pantilt import PanTiltChain
from ..geometry.pose import T_from_pose_dict, rot_y, rot_z
from ..model.calibration import Calibration, CameraResult, CaptureResult
from ..model.yamlio import read_yaml


def calibration_from_truth(session_dir, robot, with_captures: bool = True) -> Calibration:
    """The calibration a perfect calibrate would return for the simulated session in ``session_dir``.

    Fixed cameras at their true poses, pan-tilt chains with the zero offsets folded in (``T_body_pan @ Rz(pan
    offset)``, ``T_pan_tilt @ Ry(tilt offset)``: the chain at the reported angles is then the truth up to the unit's
    per-move repeatability), ``T_body_scan`` the true one, and (``with_captures``) each capture's true pose as its
    own estimate.
    """
    truth = read_yaml(Path(session_dir) / "truth.yaml")
    cameras, chains = {}, {}
    for name, spec in robot.cameras.items():
        if spec.mount == "body":
            cameras[name] = CameraResult(spec.frame, "body", T_from_pose_dict(truth["cameras"][name]["T_body_cam"]))
        else:
            cameras[name] = CameraResult(spec.frame, spec.mount, None)
    for name, c in truth.get("pan_tilts", {}).items():
        pan_off, tilt_off = c.get("zero_offset_rad", (0.0, 0.0))
        chains[name] = PanTiltChain(T_from_pose_dict(c["T_body_pan"]) @ rot_z(pan_off),
                                    T_from_pose_dict(c["T_pan_tilt"]) @ rot_y(tilt_off),
                                    T_from_pose_dict(c["T_tilt_cam"]))
    captures = {}
    if with_captures:
        for cid, c in truth.get("captures", {}).items():
            captures[cid] = {cam: CaptureResult(T_from_pose_dict(v["T_body_cam"]), None, None, 0)
                             for cam, v in c["cameras"].items()}
    return Calibration(robot=robot.name, body_frame=robot.body_frame, generated={"command": "simulated truth"},
                       T_body_scan=T_from_pose_dict(truth["T_body_scan"]), T_body_scan_rms_m=0.0, cameras=cameras,
                       pan_tilts=chains, captures=captures)


def scene_from_truth(session_dir):
    """The simulated scene (primitives and materials) of ``session_dir``'s truth.yaml."""
    from .natural import scene_from_dict

    truth = read_yaml(Path(session_dir) / "truth.yaml")
    if "scene" not in truth:
        raise KeyError(f"{session_dir}/truth.yaml has no scene (simulated before scenes were recorded)")
    return scene_from_dict(truth["scene"])
