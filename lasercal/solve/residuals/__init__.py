"""The residuals of the joint solve (:mod:`lasercal.solve.joint`), one unit per kind, as robot_calibration keeps one
cost function per file.

- :mod:`.reprojection`: ``L^-1 (uv_pred - uv)`` of one camera's detections, ``L L^T`` each detection's covariance:
  :class:`FixedCameraReprojection` (a camera on the body) and :class:`PanTiltReprojection` (a camera on a pan-tilt);
- :mod:`.epipolar`: :class:`Epipolar`, the whitened Sampson residual of a pair of detections of the same target by
  two cameras in one capture;
- :mod:`.target_prior`: :class:`TargetPrior`, ``L_t^-1 (p_body - p_scan_in_body)`` of every target;
- :mod:`.angle_prior`: :class:`AnglePrior`, ``(angle - reported) / sigma`` of every capture's pan and tilt.

A unit owns a set of rows of the residual vector and has ``evaluate(x, targets_body, res, jac)``: for the parameter
vector ``x`` (layout :class:`ParameterLayout`) and the targets it gives (``targets_body`` (N, 3), computed once per
evaluation) it writes its whitened residuals into ``res`` and the triplets of their analytic Jacobian into ``jac``
(:class:`JacobianTriplets`). The joint model lays out the rows and calls every unit in turn; a new kind of residual
is a new module here and one line there. Everything is vectorised over the unit's rows: this is the inner loop.
"""

from __future__ import annotations

from .angle_prior import AnglePrior
from .epipolar import Epipolar
from .jacobian import JacobianTriplets, ParameterLayout
from .reprojection import FixedCameraReprojection, PanTiltReprojection, fixed_camera_terms
from .target_prior import TargetPrior

__all__ = ["AnglePrior", "Epipolar", "FixedCameraReprojection", "JacobianTriplets", "PanTiltReprojection",
           "ParameterLayout", "TargetPrior", "fixed_camera_terms"]
