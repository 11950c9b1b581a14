"""Autoware sensor calibration export: the ``sensor_kit_calibration.yaml`` layout ``PARENT: {CHILD: {x, y, z, roll,
pitch, yaw}}``.

Autoware's sensor kit descriptions read this file with xacro (``xacro.load_yaml``) and put each entry into a joint
``<origin xyz="${x} ${y} ${z}" rpy="${roll} ${pitch} ${yaw}"/>`` from PARENT to CHILD, so the numbers are the URDF
convention: metres, and fixed-axis roll about x, pitch about y, yaw about z (R = Rz Ry Rx), T_parent_child. PARENT is
the calibration's body frame (a sensor kit whose base link is not the body frame needs its own T_body_kit composed
in); CHILD is each camera's body-aligned
``<camera>_link`` (x forward, y left, z up), as Autoware's camera descriptions put the optical frame below it with
rpy (-pi/2, 0, -pi/2). A pan-tilt camera is written at ``pan_rad``, ``tilt_rad`` (the sensor kit has no joints).
"""

from __future__ import annotations

import io

from ..geometry.pose import invert, xyz_rpy_from_T
from . import T_LINK_OPTICAL, camera_link, num, select_cameras


def calibration_dict(cal, cameras=None, pan_rad: float = 0.0, tilt_rad: float = 0.0, child_names=None) -> dict:
    """``{body_frame: {child: {x, y, z, roll, pitch, yaw}}}`` (floats; ``child_names``: camera -> child frame)."""
    children = {}
    for cam in select_cameras(cal, cameras):
        T_body_link = cal.T_body_cam(cam, pan_rad, tilt_rad) @ invert(T_LINK_OPTICAL)
        xyz, rpy = xyz_rpy_from_T(T_body_link)
        child = (child_names or {}).get(cam, camera_link(cam))
        children[child] = {"x": float(xyz[0]), "y": float(xyz[1]), "z": float(xyz[2]),
                           "roll": float(rpy[0]), "pitch": float(rpy[1]), "yaw": float(rpy[2])}
    return {cal.body_frame: children}


def calibration_yaml(cal, cameras=None, pan_rad: float = 0.0, tilt_rad: float = 0.0, header_lines=()) -> str:
    """The file text: a header comment, then the mapping (floats written in full, round-trip float64)."""
    from ..model.yamlio import _dump_yaml

    data = calibration_dict(cal, cameras, pan_rad, tilt_rad)
    notes = [f"T_{cal.body_frame}_<camera>_link per camera (body-aligned camera link; the optical frame is its child "
             "with rpy -pi/2 0 -pi/2): metres, URDF roll pitch yaw in radians"]
    for cam in select_cameras(cal, cameras):
        if cal.cameras[cam].mount != "body":
            notes.append(f"{camera_link(cam)} is on pan-tilt '{cal.cameras[cam].mount}', written at pan {num(pan_rad)} "
                         f"rad, tilt {num(tilt_rad)} rad (as the unit reports them)")
    stream = io.StringIO()
    for line in [*header_lines, *notes]:
        stream.write(f"# {line}\n")
    _dump_yaml(data, stream)
    return stream.getvalue()
