# Marker map of models/leg.urdf: a lower-body set (pelvis, right thigh, knee epicondyles, shank,
# malleoli, foot). Positions in metres, in the named link frame (x forward, y left, z up).
markers:
  RASI:  {frame: pelvis,  position: [0.05, -0.12, 0.0]}     # right anterior superior iliac spine
  LASI:  {frame: pelvis,  position: [0.05, 0.12, 0.0]}      # left ASIS
  RPSI:  {frame: pelvis,  position: [-0.12, -0.045, 0.02]}  # right posterior superior iliac spine
  LPSI:  {frame: pelvis,  position: [-0.12, 0.045, 0.02]}   # left PSIS
  RTHI:  {frame: femur_r, position: [0.0, -0.08, -0.22]}    # lateral thigh wand
  RTHIA: {frame: femur_r, position: [0.07, -0.02, -0.18]}   # anterior thigh
  RKNE:  {frame: femur_r, position: [0.0, -0.05, -0.42]}    # lateral femoral epicondyle
  RKNM:  {frame: femur_r, position: [0.0, 0.05, -0.42]}     # medial femoral epicondyle
  RTIB:  {frame: tibia_r, position: [0.0, -0.065, -0.2]}    # lateral shank wand
  RTIBA: {frame: tibia_r, position: [0.06, -0.01, -0.15]}   # anterior tibial crest
  RANK:  {frame: tibia_r, position: [0.0, -0.04, -0.42]}    # lateral malleolus
  RMED:  {frame: tibia_r, position: [0.0, 0.035, -0.41]}    # medial malleolus
  RHEE:  {frame: calcn_r, position: [-0.07, 0.0, 0.0]}      # posterior calcaneus
  RTOE:  {frame: calcn_r, position: [0.16, 0.0, -0.03]}     # second metatarsal head
  RMT5:  {frame: calcn_r, position: [0.11, -0.05, -0.045]}  # fifth metatarsal head
