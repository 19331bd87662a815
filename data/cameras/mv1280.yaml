%YAML 1.2
---
image_width: 1280
image_height: 1024
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 2400., 0., 639.5, 0., 2400., 511.5, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -0.12, 0.080000000000000002, 0.00020000000000000001, -0.0001,
       0. ]
distortion_model: plumb_bob
