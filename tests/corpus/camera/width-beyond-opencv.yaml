camera_matrix: [1,0,0,0,1,0,0,0,1]
image_width: 1000000000000000000000000000000
image_height: 10
