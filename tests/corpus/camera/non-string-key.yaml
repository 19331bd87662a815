camera_matrix: [1,0,0,0,1,0,0,0,1]
image_width: 10
image_height: 10
1: 2
