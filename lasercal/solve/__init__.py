"""Estimation on arrays: numpy in, frozen dataclasses out; no files, no printing, no ``sys.exit``.

Every solver whitens its residuals by the sigma of what they compare, so its cost is a chi2 and ``(J^T J)^-1`` its
covariance; the rotation math (exp/log, Jacobians, per-axis deviation, whitening) comes from
:mod:`lasercal.geometry.lie`. Following one calibration, in the order the pipeline calls them:

- :mod:`~lasercal.solve.correspond`: ``match_detections(uv, points_body, camera, T_body_cam_nominal, ...,
  options=MatchOptions())`` matches one image's detections to the scan targets (from the nominal pose, or a P3P
  search without one) and returns a ``MatchResult`` with its pose;
- :mod:`~lasercal.solve.pnp`: ``solve_pnp``, one camera pose from 3D-2D pairs (pycolmap LO-RANSAC start, weighted
  refinement, honest covariance); ``MatchResult.pnp`` is one;
- :mod:`~lasercal.solve.joint`: START HERE for the model. ``solve_joint(JointProblem, options=JointOptions())``
  refines every camera (pan-tilt chains included) and the targets over all captures, robustly, and returns a
  ``JointResult`` (poses, chains, per-capture estimates, residuals, ``pose_cov`` at any pan-tilt angles); ``crb``
  is the Cramer-Rao bound of the same problem at a known truth;
- :mod:`~lasercal.solve.consensus`: which detections of one pan-tilt capture the chain explains (an exhaustive
  consensus over its detections with the angle prior) and whether another pose explains them as well; the joint
  solve calls it in its outlier rounds;
- :mod:`~lasercal.solve.integrity`: each capture tested against the calibration of the others (linearised
  leave-one-capture-out), and the ``CaptureFlag`` records of the captures a joint solve leaves out;
- :mod:`~lasercal.solve.residuals`: the joint solve's residuals, one unit per kind (reprojection of a fixed and of
  a pan-tilt camera, epipolar pairs, target priors, angle priors): a new residual is a new module there;
- :mod:`~lasercal.solve.covariance`: the parameter covariance of the joint solve (``ParameterCovariance``), the
  pan-tilt chain's 14-parameter gauge and the Jacobians that carry the covariance to a camera pose;
- :mod:`~lasercal.solve.diagnostics`: degeneracy warnings that say what to add, block conditioning,
  leave-one-target-out cross-validation of a joint solution;
- :mod:`~lasercal.solve.repeatability`: repeatability statistics of per-capture poses (mechanism against
  estimation noise);
- :mod:`~lasercal.solve.powerup`: the power-up check's fit, pan-tilt zero offsets and camera deviations with the
  calibration held (``solve_powerup``).

The modules are imported one by one (``from lasercal.solve.joint import solve_joint``): this package imports none of
them, so that a light caller does not pay for OpenCV and pycolmap.
"""
