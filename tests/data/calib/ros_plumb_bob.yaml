# ROS camera_info YAML as written by camera_calibration (ost.yaml), per the
# camera_calibration_parsers documentation
image_width: 640
image_height: 480
camera_name: narrow_stereo
camera_matrix:
  rows: 3
  cols: 3
  data: [430.21554, 0.0, 306.6913, 0.0, 430.53169, 227.22007, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.337317, 0.118010, -0.000367, 0.000110, 0.000000]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
projection_matrix:
  rows: 3
  cols: 4
  data: [337.28311, 0.0, 306.15081, 0.0, 0.0, 378.51282, 226.64395, 0.0, 0.0, 0.0, 1.0, 0.0]
