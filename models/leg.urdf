<?xml version="1.0"?>
<!-- A 3-D right leg: pelvis (free flyer added by recon3d), 3-dof hip, knee, 2-dof ankle.
     Frames follow ROS: x forward, y left, z up. Lengths in metres, angles in radians. -->
<robot name="leg">
  <link name="pelvis">
    <visual><origin xyz="-0.03 0 0"/><geometry><box size="0.16 0.26 0.12"/></geometry></visual>
  </link>
  <link name="hip_r_1"/>
  <link name="hip_r_2"/>
  <link name="femur_r">
    <visual><origin xyz="0 0 -0.21"/><geometry><cylinder radius="0.05" length="0.40"/></geometry></visual>
  </link>
  <link name="tibia_r">
    <visual><origin xyz="0 0 -0.21"/><geometry><cylinder radius="0.04" length="0.40"/></geometry></visual>
  </link>
  <link name="talus_r"/>
  <link name="calcn_r">
    <visual><origin xyz="0.05 0 -0.04"/><geometry><box size="0.24 0.09 0.05"/></geometry></visual>
  </link>

  <joint name="hip_flexion_r" type="revolute">
    <parent link="pelvis"/><child link="hip_r_1"/>
    <origin xyz="-0.02 -0.085 -0.08"/><axis xyz="0 -1 0"/>
    <limit lower="-0.6" upper="2.0" effort="1" velocity="20"/>
  </joint>
  <joint name="hip_adduction_r" type="revolute">
    <parent link="hip_r_1"/><child link="hip_r_2"/>
    <axis xyz="1 0 0"/>
    <limit lower="-0.8" upper="0.5" effort="1" velocity="20"/>
  </joint>
  <joint name="hip_rotation_r" type="revolute">
    <parent link="hip_r_2"/><child link="femur_r"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.8" upper="0.8" effort="1" velocity="20"/>
  </joint>
  <joint name="knee_angle_r" type="revolute">
    <parent link="femur_r"/><child link="tibia_r"/>
    <origin xyz="0 0 -0.42"/><axis xyz="0 1 0"/>
    <limit lower="-0.17" upper="2.4" effort="1" velocity="20"/>
  </joint>
  <joint name="ankle_angle_r" type="revolute">
    <parent link="tibia_r"/><child link="talus_r"/>
    <origin xyz="0 0 -0.42"/><axis xyz="0 -1 0"/>
    <limit lower="-0.7" upper="0.6" effort="1" velocity="20"/>
  </joint>
  <joint name="subtalar_angle_r" type="revolute">
    <parent link="talus_r"/><child link="calcn_r"/>
    <axis xyz="1 0 0"/>
    <limit lower="-0.6" upper="0.6" effort="1" velocity="20"/>
  </joint>
</robot>
