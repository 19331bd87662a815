%YAML 1.2
---
image_width: 640
image_height: 480
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 520., 0., 322.39999999999998, 0., 520., 241.09999999999999,
       0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -0.28000000000000003, 0.089999999999999997,
       0.00080000000000000004, -0.00050000000000000001, -0.012 ]
distortion_model: plumb_bob
