body:
  box:
  - 0.1
  - 0.2
  - 0.0
emitters:
- id: a
  position:
  - 0
  - 2147483648
  - 0
- id: b
  position:
  - 0.1
  - 0
  - 0
- blink: '1101'
  colour:
  - 1
  - 0
  - 0
  half_angle_deg: 80
  id: c
  normal:
  - 0
  - 1.7976931348623157e+308
  - 1
  position:
  - 0.1
  - 0.2
  - 0
name: tri
