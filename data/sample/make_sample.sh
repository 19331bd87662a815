#!/bin/sh
# Re-creates data/sample/ (run from the repository root): a 3U cubesat approaching from 15 m to 1 m,
# 640x480 low-cost camera with strong barrel distortion, RGB frames, emitters colour-coded by the
# signs of their x and y body coordinates (so no rotation of the box maps the code onto itself).
set -e
OUT=${1:-data/sample}
TGT=$(mktemp /tmp/orthopose-3u-rgb.XXXXXX.yaml)
python3 - "$TGT" <<'PY'
import sys
from pipeline.target import load_target, Emitter, Target
t = load_target("3u")
col = {(1, 1): [1.0, 0.0, 0.0], (1, -1): [0.0, 1.0, 0.0], (-1, 1): [0.0, 0.0, 1.0], (-1, -1): [1.0, 1.0, 1.0]}
ems = [Emitter(e.id, e.position, e.normal, e.half_angle_deg,
               tuple(col[(int(e.position[0] > 0) * 2 - 1, int(e.position[1] > 0) * 2 - 1)]), e.blink)
       for e in t.emitters]
Target("3u-rgb", ems, box=t.box).save(sys.argv[1])
PY
orthopose render "$OUT" --target "$TGT" --camera lowcost640 --size 640x480 --trajectory approach \
    --range-start 15 --range-end 1 --frames 40 --fps 5 \
    --sun-intensity 1 --exposure 0.5 --emitter-peak 1.2 --seed 20 --png-level 9 --quiet
rm -f "$TGT"
