# ROAZ II autonomous surface vehicle (catamaran, about 4.2 m x 2.0 m), standing on its trailer for calibration.
# Body frame base_link: REP 103, origin on the centre line at the waterline, midships; x forward, y left, z up.
# Nominal poses are from the drawings (a few degrees and centimetres off the real mounting).
schema_version: 1
name: roaz2
description: ROAZ II ASV with a THERMAL-EYE 5000XP on a pan-tilt unit and a fixed Basler acA1300-30gc
body_frame: base_link
fiducials:
  target: {kind: sphere, diameter_m: 0.145}
  points:                                   # sphere centres in base_link, measured with a total station
    - {id: F1, xyz_m: [1.850, 0.980, 0.420]}    # port bow rail
    - {id: F2, xyz_m: [-1.720, 1.030, 0.450]}   # port stern rail
    - {id: F3, xyz_m: [0.410, 0.120, 2.180]}    # mast head
    - {id: F4, xyz_m: [-0.520, 0.930, 1.150]}   # port side of the cabin
    - {id: F5, xyz_m: [2.080, 0.210, 0.640]}    # bow post
    - {id: F6, xyz_m: [-1.950, 0.350, 0.980]}   # stern antenna post
cameras:
  visible:
    modality: visible
    frame: visible_optical
    intrinsics: roaz2_visible.yaml
    mount: body
    nominal: {xyz_m: [1.650, 0.300, 1.180], rpy_rad: [-1.5708, 0.0, -1.5708]}
  thermal:
    modality: thermal
    frame: thermal_optical
    intrinsics: roaz2_thermal.yaml
    mount: ptu
    radiometry: {kelvin_per_count: 0.01, offset_k: 0.0}   # 16-bit images in centikelvin (T = 0.01 K * count)
pan_tilts:
  ptu:
    encoders: false                         # the ROAZ II unit has no pose return: angles are commanded only
    nominal:
      T_body_pan: {xyz_m: [1.300, 0.000, 1.550], rpy_rad: [0.0, 0.0, 0.0]}
      T_pan_tilt: {xyz_m: [0.000, 0.000, 0.120], rpy_rad: [0.0, 0.0, 0.0]}
      T_tilt_cam: {xyz_m: [0.060, 0.000, 0.040], rpy_rad: [-1.5708, 0.0, -1.5708]}
repeatability_tolerance: {x_m: 0.005, y_m: 0.005, z_m: 0.005, roll_rad: 0.002, pitch_rad: 0.002, yaw_rad: 0.002}
