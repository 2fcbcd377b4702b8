<?xml version="1.0"?>
<!-- A planar crank-slider (Andersen et al., Section VI), moving in the x-y plane of the ground.
     Load with root "fixed". The tree: crank (continuous joint about z on the ground), coupler
     (continuous joint about z at the crank tip), slider (prismatic along x on the ground). The loop is
     closed by the point constraint of crank_slider.yaml (coupler far end = slider pin).
     Crank 0.2 m, coupler 0.5 m, slider line through the crank pivot. crank_centre and
     coupler_centre are the segments' body frames of the paper (x2, y2, phi2) and (x3, y3, phi3).
     Lengths in metres, angles in radians. -->
<robot name="crank_slider">
  <link name="ground">
    <visual><origin xyz="0.5 -0.05 0"/><geometry><box size="1.0 0.01 0.01"/></geometry></visual>
  </link>
  <link name="crank">
    <visual><origin xyz="0.1 0 0"/><geometry><box size="0.24 0.04 0.01"/></geometry></visual>
  </link>
  <link name="crank_centre"/>
  <link name="coupler">
    <visual><origin xyz="0.25 0 0.01"/><geometry><box size="0.54 0.04 0.01"/></geometry></visual>
  </link>
  <link name="coupler_centre"/>
  <link name="slider">
    <visual><origin xyz="0 0 -0.01"/><geometry><box size="0.12 0.08 0.02"/></geometry></visual>
  </link>

  <joint name="crank_angle" type="continuous">
    <parent link="ground"/><child link="crank"/>
    <axis xyz="0 0 1"/>
  </joint>
  <joint name="crank_centre_joint" type="fixed">
    <parent link="crank"/><child link="crank_centre"/>
    <origin xyz="0.1 0 0"/>
  </joint>
  <joint name="coupler_angle" type="continuous">
    <parent link="crank"/><child link="coupler"/>
    <origin xyz="0.2 0 0"/><axis xyz="0 0 1"/>
  </joint>
  <joint name="coupler_centre_joint" type="fixed">
    <parent link="coupler"/><child link="coupler_centre"/>
    <origin xyz="0.25 0 0"/>
  </joint>
  <joint name="slider_position" type="prismatic">
    <parent link="ground"/><child link="slider"/>
    <axis xyz="1 0 0"/>
    <limit lower="0.25" upper="0.8" effort="1" velocity="10"/>
  </joint>
</robot>
