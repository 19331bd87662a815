%YAML:1.0
---
camera_matrix: !!opencv-matrix {rows: .inf, cols: 3, dt: d, data: [1,0,0,0,1,0,0,0,1]}
image_width: 10
image_height: 10
