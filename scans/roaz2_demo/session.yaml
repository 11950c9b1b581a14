# lasercal simulated session, seed 2026, plan calibration
# ground truth is in truth.yaml (not read by the calibration)
schema_version: 1
robot: ../../robots/roaz2.yaml
scan:
  file: scan.e57
  targets:
  - kind: sphere
    diameter_m: 0.145
  - kind: circle
    diameter_m: 0.1
  - kind: checkerboard
    size_m: 0.2
captures:
- id: c001
  stamp: '2026-12-12T10:00:03.013Z'
  pan_tilt:
    ptu:
      pan_rad: -0.225
      tilt_rad: 0.0
  images:
    visible: images/visible/c001.png
    thermal: images/thermal/c001.png
- id: c002
  stamp: '2026-12-12T10:00:06.020Z'
  pan_tilt:
    ptu:
      pan_rad: -0.225
      tilt_rad: 0.1
  images:
    thermal: images/thermal/c002.png
- id: c003
  stamp: '2026-12-12T10:00:09.006Z'
  pan_tilt:
    ptu:
      pan_rad: -0.1125
      tilt_rad: 0.1
  images:
    thermal: images/thermal/c003.png
- id: c004
  stamp: '2026-12-12T10:00:12.014Z'
  pan_tilt:
    ptu:
      pan_rad: 0.0
      tilt_rad: 0.0
  images:
    visible: images/visible/c004.png
    thermal: images/thermal/c004.png
- id: c005
  stamp: '2026-12-12T10:00:15.015Z'
  pan_tilt:
    ptu:
      pan_rad: 0.0
      tilt_rad: 0.1
  images:
    thermal: images/thermal/c005.png
- id: c006
  stamp: '2026-12-12T10:00:18.014Z'
  pan_tilt:
    ptu:
      pan_rad: 0.1125
      tilt_rad: 0.0
  images:
    thermal: images/thermal/c006.png
- id: c007
  stamp: '2026-12-12T10:00:21.014Z'
  pan_tilt:
    ptu:
      pan_rad: 0.225
      tilt_rad: 0.0
  images:
    visible: images/visible/c007.png
    thermal: images/thermal/c007.png
- id: c008
  stamp: '2026-12-12T10:00:24.013Z'
  pan_tilt:
    ptu:
      pan_rad: 0.225
      tilt_rad: 0.1
  images:
    thermal: images/thermal/c008.png
