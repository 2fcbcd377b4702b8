# Full-body marker map for example-robot-data's human.urdf (recon3d fit --urdf human).
# Plug-in-Gait names plus 8 added markers (MEL, MC5, MT5, MT1) that make the forearm, wrist
# and ankle rotations observable; HUMAN_MARKERS.md says where each one sits and why.
# Positions in metres, in the named link frame (ISB axes: x forward, y up, z to the right),
# on the skin surface of the model's meshes plus 8 mm (marker radius and base).
markers:
  # Head (middle_head: origin at the cervical joint)
  LFHD: {frame: middle_head, position: [0.054, 0.184, -0.080]}      # left temple
  RFHD: {frame: middle_head, position: [0.054, 0.184, 0.080]}       # right temple
  LBHD: {frame: middle_head, position: [-0.054, 0.165, -0.080]}     # back of the head, left
  RBHD: {frame: middle_head, position: [-0.054, 0.165, 0.080]}      # back of the head, right
  # Trunk (middle_thorax: origin at the thoracic joint)
  C7:   {frame: middle_thorax, position: [-0.115, 0.235, 0.000]}    # 7th cervical spinous process
  T10:  {frame: middle_thorax, position: [-0.112, -0.020, 0.000]}   # 10th thoracic spinous process
  CLAV: {frame: middle_thorax, position: [0.106, 0.205, 0.000]}     # jugular notch
  STRN: {frame: middle_thorax, position: [0.106, -0.020, 0.000]}    # xiphoid process
  RBAK: {frame: middle_thorax, position: [-0.099, 0.130, 0.070]}    # right scapula (asymmetry)
  # Left arm
  LSHO: {frame: left_clavicle, position: [0.008, -0.033, -0.205]}   # acromio-clavicular joint
  LUPA: {frame: left_upperarm, position: [-0.018, -0.140, -0.062]}  # lateral upper arm
  LELB: {frame: left_upperarm, position: [0.000, -0.255, -0.052]}   # lateral humeral epicondyle
  LMEL: {frame: left_upperarm, position: [0.000, -0.255, 0.052]}    # medial humeral epicondyle
  LFRM: {frame: left_lowerarm, position: [-0.049, -0.150, -0.024]}  # dorsal forearm
  LWRA: {frame: left_lowerarm, position: [0.003, -0.250, -0.048]}   # radial styloid (thumb side)
  LWRB: {frame: left_lowerarm, position: [0.003, -0.250, 0.048]}    # ulnar styloid (little-finger side)
  LFIN: {frame: left_hand, position: [-0.009, -0.095, -0.020]}      # 2nd metacarpal head, dorsum
  LMC5: {frame: left_hand, position: [-0.003, -0.095, 0.030]}       # 5th metacarpal head, dorsum
  # Right arm
  RSHO: {frame: right_clavicle, position: [0.008, -0.033, 0.205]}   # acromio-clavicular joint
  RUPA: {frame: right_upperarm, position: [-0.018, -0.140, 0.062]}  # lateral upper arm
  RELB: {frame: right_upperarm, position: [0.000, -0.255, 0.052]}   # lateral humeral epicondyle
  RMEL: {frame: right_upperarm, position: [0.000, -0.255, -0.052]}  # medial humeral epicondyle
  RFRM: {frame: right_lowerarm, position: [-0.049, -0.150, 0.024]}  # dorsal forearm
  RWRA: {frame: right_lowerarm, position: [0.003, -0.250, 0.048]}   # radial styloid (thumb side)
  RWRB: {frame: right_lowerarm, position: [0.003, -0.250, -0.048]}  # ulnar styloid (little-finger side)
  RFIN: {frame: right_hand, position: [-0.009, -0.095, 0.020]}      # 2nd metacarpal head, dorsum
  RMC5: {frame: right_hand, position: [-0.003, -0.095, -0.030]}     # 5th metacarpal head, dorsum
  # Pelvis (middle_pelvis: origin at the lumbar joint)
  LASI: {frame: middle_pelvis, position: [0.067, -0.020, -0.096]}   # anterior superior iliac spine
  RASI: {frame: middle_pelvis, position: [0.067, -0.020, 0.096]}    # anterior superior iliac spine
  LPSI: {frame: middle_pelvis, position: [-0.111, 0.000, -0.045]}   # posterior superior iliac spine
  RPSI: {frame: middle_pelvis, position: [-0.111, 0.000, 0.045]}    # posterior superior iliac spine
  # Left leg
  LTHI: {frame: left_upperleg, position: [-0.008, -0.260, -0.078]}  # lateral thigh, lower third
  LKNE: {frame: left_upperleg, position: [0.000, -0.420, -0.060]}   # lateral femoral epicondyle
  LTIB: {frame: left_lowerleg, position: [-0.006, -0.270, -0.064]}  # lateral shank, lower third
  LANK: {frame: left_lowerleg, position: [0.000, -0.420, -0.054]}   # lateral malleolus
  LHEE: {frame: left_foot, position: [-0.072, -0.040, 0.000]}       # posterior calcaneus
  LTOE: {frame: left_foot, position: [0.150, -0.015, 0.000]}        # 2nd metatarsal head, dorsum
  LMT5: {frame: left_foot, position: [0.120, -0.055, -0.064]}       # 5th metatarsal head
  LMT1: {frame: left_foot, position: [0.130, -0.055, 0.062]}        # 1st metatarsal head
  # Right leg
  RTHI: {frame: right_upperleg, position: [-0.008, -0.260, 0.078]}  # lateral thigh, lower third
  RKNE: {frame: right_upperleg, position: [0.000, -0.420, 0.060]}   # lateral femoral epicondyle
  RTIB: {frame: right_lowerleg, position: [-0.006, -0.270, 0.064]}  # lateral shank, lower third
  RANK: {frame: right_lowerleg, position: [0.000, -0.420, 0.054]}   # lateral malleolus
  RHEE: {frame: right_foot, position: [-0.072, -0.040, 0.000]}      # posterior calcaneus
  RTOE: {frame: right_foot, position: [0.150, -0.015, 0.000]}       # 2nd metatarsal head, dorsum
  RMT5: {frame: right_foot, position: [0.120, -0.055, 0.064]}       # 5th metatarsal head
  RMT1: {frame: right_foot, position: [0.130, -0.055, -0.062]}      # 1st metatarsal head
