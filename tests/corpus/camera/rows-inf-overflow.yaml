camera_matrix:
- - 500
  - 0
  - 320
- - 0
  - 500
  - 240
- - 0
  - 0
  - 1
distortion_coefficients:
- 0.1
- -0.05
- 0
- 0
- 0.01
- 0.002
- 0.001
- 0.0005
image_height: 480
image_width: .inf
