# THERMAL-EYE 5000XP (320x240, 24 x 18 deg, f/1.0), intrinsics from a heated-board calibration
image_width: 320
image_height: 240
camera_name: roaz2_thermal
camera_matrix: {rows: 3, cols: 3, data: [752.7, 0.0, 161.4, 0.0, 757.1, 118.6, 0.0, 0.0, 1.0]}
distortion_model: plumb_bob
distortion_coefficients: {rows: 1, cols: 5, data: [-0.182, 0.094, 0.00051, -0.00034, 0.0]}
rectification_matrix: {rows: 3, cols: 3, data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]}
projection_matrix: {rows: 3, cols: 4, data: [752.7, 0.0, 161.4, 0.0, 0.0, 757.1, 118.6, 0.0, 0.0, 0.0, 1.0, 0.0]}
