<?xml version="1.0"?>
<!--
  planar4: the 4-link planar redundant arm of the paper's Section IV simulations
  (Tsuji, Kaneko et al., "Noncontact Impedance Control for Redundant Manipulators", 1999).

  * Horizontal plane (x-y). Four revolute joints j1..j4 about z with RELATIVE angles:
    the absolute angle of link k is theta_1 + ... + theta_k. Joint k+1 sits at (0.2, 0, 0)
    in link k's frame; the fixed joint ee_joint puts the massless link "ee" at the tip of
    link4 (0.2 m along link4's x axis).
  * LINK LENGTH 0.2 m, NOT the 0.4 m printed in the paper (docs/paper.md I1): with
    theta(0) = [pi/2, -pi/4, -pi/4, -pi/4] the tip is at l*(1+sqrt2, 1), and only l = 0.2
    reproduces the paper's X_d(0) = ((1+sqrt2)/5, 0.2). With 0.4 the arm would jump at t = 0.
  * Mass 3.75 kg per link, centre of mass at mid-link (0.1 m).
  * Inertia Ixx = Iyy = Izz = 0.8 kg m^2 about the COM: the paper's value, PHYSICALLY
    IMPOSSIBLE for a 3.75 kg body within a 0.2 m link (at most m(L/2)^2 = 0.0375 kg m^2;
    a uniform rod gives 0.0125) but harmless in simulation (docs/paper.md I1b). Only Izz
    matters for motion in the plane.
  * Joint limits are not given by the paper: wide (+-2 pi), effort 200 N m, velocity
    10 rad/s (assumptions). No friction (damping 0), as in the paper's simulations.
  * Visual boxes are decoration only (no collision geometry).
-->
<robot name="planar4">
  <material name="grey"><color rgba="0.6 0.6 0.6 1"/></material>
  <material name="blue"><color rgba="0.2 0.4 0.8 1"/></material>

  <link name="base">
    <visual>
      <geometry><cylinder radius="0.03" length="0.04"/></geometry>
      <material name="grey"/>
    </visual>
  </link>

  <link name="link1">
    <inertial>
      <origin xyz="0.1 0 0" rpy="0 0 0"/>
      <mass value="3.75"/>
      <inertia ixx="0.8" ixy="0" ixz="0" iyy="0.8" iyz="0" izz="0.8"/>
    </inertial>
    <visual>
      <origin xyz="0.1 0 0" rpy="0 0 0"/>
      <geometry><box size="0.2 0.03 0.03"/></geometry>
      <material name="blue"/>
    </visual>
  </link>
  <link name="link2">
    <inertial>
      <origin xyz="0.1 0 0" rpy="0 0 0"/>
      <mass value="3.75"/>
      <inertia ixx="0.8" ixy="0" ixz="0" iyy="0.8" iyz="0" izz="0.8"/>
    </inertial>
    <visual>
      <origin xyz="0.1 0 0" rpy="0 0 0"/>
      <geometry><box size="0.2 0.03 0.03"/></geometry>
      <material name="blue"/>
    </visual>
  </link>
  <link name="link3">
    <inertial>
      <origin xyz="0.1 0 0" rpy="0 0 0"/>
      <mass value="3.75"/>
      <inertia ixx="0.8" ixy="0" ixz="0" iyy="0.8" iyz="0" izz="0.8"/>
    </inertial>
    <visual>
      <origin xyz="0.1 0 0" rpy="0 0 0"/>
      <geometry><box size="0.2 0.03 0.03"/></geometry>
      <material name="blue"/>
    </visual>
  </link>
  <link name="link4">
    <inertial>
      <origin xyz="0.1 0 0" rpy="0 0 0"/>
      <mass value="3.75"/>
      <inertia ixx="0.8" ixy="0" ixz="0" iyy="0.8" iyz="0" izz="0.8"/>
    </inertial>
    <visual>
      <origin xyz="0.1 0 0" rpy="0 0 0"/>
      <geometry><box size="0.2 0.03 0.03"/></geometry>
      <material name="blue"/>
    </visual>
  </link>
  <link name="ee"/>

  <joint name="j1" type="revolute">
    <parent link="base"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" effort="200" velocity="10"/>
    <dynamics damping="0" friction="0"/>
  </joint>
  <joint name="j2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0.2 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" effort="200" velocity="10"/>
    <dynamics damping="0" friction="0"/>
  </joint>
  <joint name="j3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0.2 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" effort="200" velocity="10"/>
    <dynamics damping="0" friction="0"/>
  </joint>
  <joint name="j4" type="revolute">
    <parent link="link3"/>
    <child link="link4"/>
    <origin xyz="0.2 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" effort="200" velocity="10"/>
    <dynamics damping="0" friction="0"/>
  </joint>
  <joint name="ee_joint" type="fixed">
    <parent link="link4"/>
    <child link="ee"/>
    <origin xyz="0.2 0 0" rpy="0 0 0"/>
  </joint>
</robot>
