"""The jobs a user runs, composed from the layers below (model, scan, image, solve); no argument parsing, no
printing (progress goes to a callback), results as records.

Entry points, one module each:

- :func:`lasercal.pipeline.validate.validate_session`: a session checked before it is calibrated;
- :func:`lasercal.pipeline.scan_side.register_session`: the scan side (targets in the scan or picked points,
  fiducials matched, ``T_body_scan``);
- :func:`lasercal.pipeline.observe.observe_capture`: where a detection becomes an observation; the one per-image
  step (predict, detect, validate, associate, PnP match) of calibrate and check;
- :func:`lasercal.pipeline.calibrate.calibrate`: a whole calibration, session -> :class:`CalibrationRun`
  (the Calibration, its :class:`lasercal.model.details.CalibrationDetails`, the log);
- :func:`lasercal.pipeline.repeatability.repeatability`: how well one camera returns to a pose;
- :func:`lasercal.pipeline.check.power_up_check`: the power-up check against an existing calibration.

The command-line modules in :mod:`lasercal.commands` call these and write or print what they return; a notebook
can call them the same way with a loaded :class:`lasercal.model.Session`.
"""
