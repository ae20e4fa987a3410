<?xml version="1.0"?>
<!--
  dd3: the three-joint planar direct-drive robot (KOBELCO) of the paper's Section V
  experiments, link parameters from its Table I (Tsuji, Kaneko et al., 1999).

                      link1    link2    link3
    length (m)        0.25     0.25     0.125
    mass (kg)         20.8     13.2     8.84
    COM (m)           0.064    0.065    0.031
    inertia (kg m^2)  0.334    0.196    0.0851
    friction (N m s)  2.69     1.88     0.0634

  Interpretation of Table I (docs/paper.md I16; ASSUMPTIONS, the paper does not say):
  * "Center of mass" is the distance from the link's proximal joint along the link (x axis).
  * "Moment of inertia" is Izz about the link's centre of mass.
  * "Joint friction" is viscous, tau = -damping * dq (URDF <dynamics damping>, N m s/rad).
  * Ixx and Iyy are not given; they are set equal to Izz (a valid rigid-body inertia; they
    have no effect on motion in the plane).
  * Horizontal plane (x-y), revolute joints about z with RELATIVE angles (docs/paper.md I15).
  * Limits are not in the paper and are ASSUMPTIONS sized for a direct-drive arm:
    effort 200 / 100 / 30 N m, velocity 6 / 8 / 10 rad/s, position +-pi.
  * ee is a massless frame at the tip of link3 (0.125 m along link3's x axis).
  * Visual boxes are decoration only (no collision geometry).
-->
<robot name="dd3">
  <material name="grey"><color rgba="0.6 0.6 0.6 1"/></material>
  <material name="orange"><color rgba="0.9 0.5 0.1 1"/></material>

  <link name="base">
    <visual>
      <geometry><cylinder radius="0.06" length="0.08"/></geometry>
      <material name="grey"/>
    </visual>
  </link>

  <link name="link1">
    <inertial>
      <origin xyz="0.064 0 0" rpy="0 0 0"/>
      <mass value="20.8"/>
      <inertia ixx="0.334" ixy="0" ixz="0" iyy="0.334" iyz="0" izz="0.334"/>
    </inertial>
    <visual>
      <origin xyz="0.125 0 0" rpy="0 0 0"/>
      <geometry><box size="0.25 0.06 0.05"/></geometry>
      <material name="orange"/>
    </visual>
  </link>
  <link name="link2">
    <inertial>
      <origin xyz="0.065 0 0" rpy="0 0 0"/>
      <mass value="13.2"/>
      <inertia ixx="0.196" ixy="0" ixz="0" iyy="0.196" iyz="0" izz="0.196"/>
    </inertial>
    <visual>
      <origin xyz="0.125 0 0" rpy="0 0 0"/>
      <geometry><box size="0.25 0.05 0.04"/></geometry>
      <material name="orange"/>
    </visual>
  </link>
  <link name="link3">
    <inertial>
      <origin xyz="0.031 0 0" rpy="0 0 0"/>
      <mass value="8.84"/>
      <inertia ixx="0.0851" ixy="0" ixz="0" iyy="0.0851" iyz="0" izz="0.0851"/>
    </inertial>
    <visual>
      <origin xyz="0.0625 0 0" rpy="0 0 0"/>
      <geometry><box size="0.125 0.04 0.03"/></geometry>
      <material name="orange"/>
    </visual>
  </link>
  <link name="ee"/>

  <joint name="j1" type="revolute">
    <parent link="base"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" effort="200" velocity="6"/>
    <dynamics damping="2.69" friction="0"/>
  </joint>
  <joint name="j2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0.25 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" effort="100" velocity="8"/>
    <dynamics damping="1.88" friction="0"/>
  </joint>
  <joint name="j3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0.25 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" effort="30" velocity="10"/>
    <dynamics damping="0.0634" friction="0"/>
  </joint>
  <joint name="ee_joint" type="fixed">
    <parent link="link3"/>
    <child link="ee"/>
    <origin xyz="0.125 0 0" rpy="0 0 0"/>
  </joint>
</robot>
