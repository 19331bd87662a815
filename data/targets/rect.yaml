name: rect
body:
  box: [0.1, 0.3, 0.0]
emitters:
- id: R1
  position: [-0.05, -0.15, 0.0]
  normal: [0.0, 0.0, 1.0]
  half_angle_deg: 85.0
- id: R2
  position: [0.05, -0.15, 0.0]
  normal: [0.0, 0.0, 1.0]
  half_angle_deg: 85.0
- id: R3
  position: [0.05, 0.15, 0.0]
  normal: [0.0, 0.0, 1.0]
  half_angle_deg: 85.0
- id: R4
  position: [-0.05, 0.15, 0.0]
  normal: [0.0, 0.0, 1.0]
  half_angle_deg: 85.0
