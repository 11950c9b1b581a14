"""camera_info YAML export (camera_calibration_parsers layout), one document per camera.

The intrinsics are those of the robot description (the calibration does not change them); each document is headed
by a comment naming the camera's ``frame_id`` (its optical frame in the calibration), which the driver must publish.
``camera_name`` is the camera's name in the calibration, as in every other export (OpenCV's ``camera_name``,
the URDF's ``<camera>_link``), whatever name the robot's own intrinsics file gave it.
"""

from __future__ import annotations

import io


def camera_info_yaml(model, camera: str, frame: str, header_lines=()) -> str:
    """One camera_info document for ``model`` (:class:`~lasercal.geometry.camera.CameraModel`), named ``camera``."""
    from dataclasses import replace

    from ..model.yamlio import _dump_yaml

    model = replace(model, name=camera)

    stream = io.StringIO()
    for line in header_lines:
        stream.write(f"# {line}\n")
    stream.write(f"# camera {camera}: frame_id {frame} (optical frame: z forward, x right, y down)\n")
    _dump_yaml(model.to_camera_info(), stream)
    return stream.getvalue()


def camera_info_documents(cal, robot, cameras, header_lines=()) -> dict[str, str]:
    """``{camera: camera_info YAML text}`` for the given cameras."""
    return {cam: camera_info_yaml(robot.cameras[cam].intrinsics, cam, cal.cameras[cam].frame, header_lines)
            for cam in cameras}


def multi_document(texts) -> str:
    """Join YAML documents with ``---`` (a single document stays plain)."""
    texts = list(texts)
    if len(texts) == 1:
        return texts[0]
    return "".join(f"---\n{t}" for t in texts)
