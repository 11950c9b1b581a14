# TIGRE autonomous ground robot for outdoor exploration (about 1.6 m x 1.0 m), on level ground.
# Body frame base_link: REP 103, origin on the ground below the centre of the axles; x forward, y left, z up.
schema_version: 1
name: tigre
description: TIGRE ground robot with a thermal camera on a pan-tilt unit with encoders and a fixed visible camera
body_frame: base_link
fiducials:
  target: {kind: sphere, diameter_m: 0.145}
  points:
    - {id: T1, xyz_m: [0.820, 0.540, 0.950]}
    - {id: T2, xyz_m: [-0.790, 0.560, 0.990]}
    - {id: T3, xyz_m: [0.150, 0.080, 1.900]}
    - {id: T4, xyz_m: [-0.310, 0.520, 1.310]}
    - {id: T5, xyz_m: [0.880, -0.120, 1.120]}
cameras:
  visible:
    modality: visible
    frame: visible_optical
    intrinsics: tigre_visible.yaml
    mount: body
    nominal: {xyz_m: [0.780, 0.150, 1.250], rpy_rad: [-1.5708, 0.0, -1.5708]}
  thermal:
    modality: thermal
    frame: thermal_optical
    intrinsics: tigre_thermal.yaml
    mount: ptu
pan_tilts:
  ptu:
    encoders: true
    nominal:
      T_body_pan: {xyz_m: [0.450, 0.000, 1.500], rpy_rad: [0.0, 0.0, 0.0]}
      T_pan_tilt: {xyz_m: [0.000, 0.000, 0.100], rpy_rad: [0.0, 0.0, 0.0]}
      T_tilt_cam: {xyz_m: [0.050, 0.000, 0.035], rpy_rad: [-1.5708, 0.0, -1.5708]}
repeatability_tolerance: {x_m: 0.005, y_m: 0.005, z_m: 0.005, roll_rad: 0.002, pitch_rad: 0.002, yaw_rad: 0.002}
