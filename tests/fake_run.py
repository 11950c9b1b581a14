"""A calibration result made in milliseconds, for tests of what the commands do with one (publish, refuse, exit).

``fake_run(session)`` returns a :class:`lasercal.pipeline.calibrate.CalibrationRun` built through the typed records
(the writers check it loads back): every camera of the robot at its drawings' nominal pose, unless ``left_out``
names cameras to leave out (as when every image of one is unusable). ``patch_calibrate(monkeypatch)`` makes
``lasercal calibrate`` use it instead of solving, so a command test costs the session load only.
"""

from __future__ import annotations

import numpy as np

from lasercal.geometry.pose import AXES
from lasercal.model.calibration import Calibration, CameraResult
from lasercal.model.details import (CalibrationDetails, CameraDetails, CaptureDetails, Diagnostics, ImageDetails,
                                    JointDetails, ScanDetails, SkippedImage, TargetDetails)
from lasercal.pipeline.calibrate import CalibrationRun

SIGMA = {k: 0.001 for k in AXES}


class FakeRun(CalibrationRun):
    """A CalibrationRun without a solved problem: a pan-tilt camera's pose is its chain, its sigma 1 mm / mrad."""

    def pose_sigma(self, camera, pan_rad=0.0, tilt_rad=0.0):
        return self.calibration.T_body_cam(camera, pan_rad, tilt_rad), np.full(6, 0.001)
UNUSABLE = "no target found in the image (is the camera covered?)"


def fake_run(session, left_out=(), tag: str = "fake") -> CalibrationRun:
    """A CalibrationRun of ``session`` without solving (see the module docstring); ``tag`` goes into the log and
    the details' warnings, to tell runs apart."""
    robot = session.robot
    cameras = {}
    for name, spec in robot.cameras.items():
        if name in left_out:
            continue
        if spec.mount == "body":
            cameras[name] = CameraResult(spec.frame, "body", spec.nominal_T_body_cam, dict(SIGMA), 0.1,
                                         np.eye(6) * 1e-6)
        else:
            cameras[name] = CameraResult(spec.frame, spec.mount, None, None, 0.1)
    chains = {p: robot.pan_tilts[p].nominal for p in {c.mount for c in cameras.values() if c.mount != "body"}}
    cal = Calibration(robot.name, robot.body_frame, {}, np.eye(4), 0.001, cameras, chains, {},
                      robot_file=str(robot.path))
    captures, skipped = {}, []
    for cap in session.captures:
        images = {}
        for cam, path in cap.images.items():
            if cam in left_out:
                images[cam] = ImageDetails(str(path), "skipped", UNUSABLE)
                skipped.append(SkippedImage(cap.id, cam, UNUSABLE))
            else:
                images[cam] = ImageDetails(str(path), "ok", None, rms_px=0.1)
        captures[cap.id] = CaptureDetails(dict(cap.pan_tilt), images)
    details = CalibrationDetails(
        str(session.path), str(robot.path),
        ScanDetails(str(session.scan_file), 100, dict(SIGMA), {}, (), np.zeros((0, 3))),
        {"T01": TargetDetails("sphere", np.array([5.0, 0.0, 1.0]), np.full(3, 0.001), 100)},
        {n: CameraDetails(c.modality, c.mount, c.intrinsics.width, c.intrinsics.height, c.intrinsics.K,
                          np.asarray(c.intrinsics.dist, float), c.intrinsics.distortion_model)
         for n, c in robot.cameras.items()},
        captures, Diagnostics(warnings=(tag,), skipped=tuple(skipped)), JointDetails(10, 6, 0.01))
    warnings = [f"camera '{c}': no capture could be matched; it is left out of the result" for c in left_out]
    return FakeRun(cal, details, log=[tag], warnings=warnings)


def patch_calibrate(monkeypatch, left_out=(), tag: str = "fake") -> list:
    """Make ``lasercal calibrate`` return :func:`fake_run`; returns the list of sessions it was called with."""
    import lasercal.pipeline.calibrate as pc

    calls = []

    def calibrate(session, progress=None, *, force=False):
        calls.append(session)
        return fake_run(session, left_out, tag)

    monkeypatch.setattr(pc, "calibrate", calibrate)
    return calls
