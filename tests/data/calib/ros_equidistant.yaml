image_width: 752
image_height: 480
camera_name: fisheye_cam
camera_matrix:
  rows: 3
  cols: 3
  data: [285.72, 0.0, 376.5, 0.0, 285.93, 239.25, 0.0, 0.0, 1.0]
distortion_model: equidistant
distortion_coefficients:
  rows: 1
  cols: 4
  data: [-0.0131, 0.0472, -0.0452, 0.0083]
