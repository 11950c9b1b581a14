# Basler acA1300-30gc (1278x958, 3.75 um pixels) with a 4.5 mm lens: about 56 x 44 deg
image_width: 1278
image_height: 958
camera_name: roaz2_visible
camera_matrix: {rows: 3, cols: 3, data: [1201.3, 0.0, 641.2, 0.0, 1200.6, 476.9, 0.0, 0.0, 1.0]}
distortion_model: plumb_bob
distortion_coefficients: {rows: 1, cols: 5, data: [-0.231, 0.071, 0.00042, 0.00027, -0.0083]}
rectification_matrix: {rows: 3, cols: 3, data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]}
projection_matrix: {rows: 3, cols: 4, data: [1201.3, 0.0, 641.2, 0.0, 0.0, 1200.6, 476.9, 0.0, 0.0, 0.0, 1.0, 0.0]}
