image_width: 1280
image_height: 1024
camera_name: mv_cam
camera_matrix: {rows: 3, cols: 3, data: [2401.5, 0, 640.25, 0, 2399.75, 512.125, 0, 0, 1]}
distortion_model: rational_polynomial
distortion_coefficients: {rows: 1, cols: 8, data: [-0.5, 0.25, 0.001, -0.002, 0.03, -0.1, 0.2, 0.05]}
rectification_matrix: {rows: 3, cols: 3, data: [1, 0, 0, 0, 1, 0, 0, 0, 1]}
projection_matrix: {rows: 3, cols: 4, data: [2401.5, 0, 640.25, 0, 0, 2399.75, 512.125, 0, 0, 0, 1, 0]}
