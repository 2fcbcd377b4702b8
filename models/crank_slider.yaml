# Marker map of models/crank_slider.urdf: 9 markers numbered 1-9 from left to right in the reference
# pose (crank along +x, all joint angles 0, slider at 0.7 m): three on the crank, three on the
# coupler, three on the slider. Positions in metres, in the named link frame (x along the segment).
markers:
  M1: {frame: crank,   position: [0.04, 0.02, 0.0]}
  M2: {frame: crank,   position: [0.10, -0.02, 0.0]}
  M3: {frame: crank,   position: [0.16, 0.02, 0.0]}
  M4: {frame: coupler, position: [0.10, 0.02, 0.0]}
  M5: {frame: coupler, position: [0.25, -0.02, 0.0]}
  M6: {frame: coupler, position: [0.40, 0.02, 0.0]}
  M7: {frame: slider,  position: [-0.04, 0.03, 0.0]}
  M8: {frame: slider,  position: [0.0, -0.03, 0.0]}
  M9: {frame: slider,  position: [0.05, 0.03, 0.0]}
constraints:
  # the third revolute joint: the coupler's far end is pinned to the slider
  - {type: point, frame_a: coupler, point_a: [0.5, 0.0, 0.0], frame_b: slider, point_b: [0.0, 0.0, 0.0]}
