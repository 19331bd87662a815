%YAML 1.2
---
image_width: 640
image_height: 480
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 520.125, 0., 322.375, 0., 519.875, 241.0625, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 8
   dt: d
   data: [ -0.25, 0.0625, 0.001, -0.0005, 0.0, 0.125, 0.03125, 0.0 ]
distortion_model: rational
