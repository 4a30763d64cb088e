<?xml version="1.0"?>
<!-- A cabinet with one top drawer for the Cabinet tasks. Origin: centre of the carcass (0.4 deep, 0.6 wide,
     0.7 tall); the front faces +x. The drawer slides out along +x on a prismatic joint with 0.4 m of travel
     (PixMC's sektion drawer, damping 10); "drawer_handle" is a horizontal bar whose origin is the grasp point. -->
<robot name="cabinet">
  <material name="wood"><color rgba="0.80 0.72 0.58 1"/></material>
  <material name="front"><color rgba="0.90 0.86 0.78 1"/></material>
  <material name="metal"><color rgba="0.15 0.15 0.18 1"/></material>
  <link name="carcass">
    <inertial><mass value="20"/><inertia ixx="1" ixy="0" ixz="0" iyy="1" iyz="0" izz="1"/></inertial>
    <!-- top, bottom, left, right, back, lower front -->
    <visual><origin xyz="0 0 0.34"/><geometry><box size="0.4 0.6 0.02"/></geometry><material name="wood"/></visual>
    <collision><origin xyz="0 0 0.34"/><geometry><box size="0.4 0.6 0.02"/></geometry></collision>
    <visual><origin xyz="0 0 -0.34"/><geometry><box size="0.4 0.6 0.02"/></geometry><material name="wood"/></visual>
    <collision><origin xyz="0 0 -0.34"/><geometry><box size="0.4 0.6 0.02"/></geometry></collision>
    <visual><origin xyz="0 0.29 0"/><geometry><box size="0.4 0.02 0.7"/></geometry><material name="wood"/></visual>
    <collision><origin xyz="0 0.29 0"/><geometry><box size="0.4 0.02 0.7"/></geometry></collision>
    <visual><origin xyz="0 -0.29 0"/><geometry><box size="0.4 0.02 0.7"/></geometry><material name="wood"/></visual>
    <collision><origin xyz="0 -0.29 0"/><geometry><box size="0.4 0.02 0.7"/></geometry></collision>
    <visual><origin xyz="-0.19 0 0"/><geometry><box size="0.02 0.6 0.7"/></geometry><material name="wood"/></visual>
    <collision><origin xyz="-0.19 0 0"/><geometry><box size="0.02 0.6 0.7"/></geometry></collision>
    <visual><origin xyz="0.19 0 -0.12"/><geometry><box size="0.02 0.58 0.44"/></geometry><material name="front"/></visual>
    <collision><origin xyz="0.19 0 -0.12"/><geometry><box size="0.02 0.58 0.44"/></geometry></collision>
  </link>
  <link name="drawer">
    <inertial><origin xyz="0 0 -0.05"/><mass value="2"/><inertia ixx="0.05" ixy="0" ixz="0" iyy="0.05" iyz="0" izz="0.05"/></inertial>
    <!-- front panel, bottom, sides, back -->
    <visual><origin xyz="0.2 0 0"/><geometry><box size="0.02 0.56 0.22"/></geometry><material name="front"/></visual>
    <collision><origin xyz="0.2 0 0"/><geometry><box size="0.02 0.56 0.22"/></geometry></collision>
    <visual><origin xyz="0.005 0 -0.095"/><geometry><box size="0.37 0.52 0.01"/></geometry><material name="wood"/></visual>
    <collision><origin xyz="0.005 0 -0.095"/><geometry><box size="0.37 0.52 0.01"/></geometry></collision>
    <visual><origin xyz="0.005 0.255 -0.03"/><geometry><box size="0.37 0.01 0.14"/></geometry><material name="wood"/></visual>
    <collision><origin xyz="0.005 0.255 -0.03"/><geometry><box size="0.37 0.01 0.14"/></geometry></collision>
    <visual><origin xyz="0.005 -0.255 -0.03"/><geometry><box size="0.37 0.01 0.14"/></geometry><material name="wood"/></visual>
    <collision><origin xyz="0.005 -0.255 -0.03"/><geometry><box size="0.37 0.01 0.14"/></geometry></collision>
    <visual><origin xyz="-0.175 0 -0.03"/><geometry><box size="0.01 0.52 0.14"/></geometry><material name="wood"/></visual>
    <collision><origin xyz="-0.175 0 -0.03"/><geometry><box size="0.01 0.52 0.14"/></geometry></collision>
  </link>
  <joint name="drawer_joint" type="prismatic">
    <parent link="carcass"/>
    <child link="drawer"/>
    <origin xyz="0 0 0.215"/>
    <axis xyz="1 0 0"/>
    <limit lower="0" upper="0.4" effort="1000" velocity="10"/>
    <dynamics damping="10" friction="0"/>
  </joint>
  <link name="drawer_handle">
    <inertial><mass value="0.1"/><inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/></inertial>
    <!-- bar along y, and two standoffs back to the front panel -->
    <visual><geometry><box size="0.02 0.2 0.02"/></geometry><material name="metal"/></visual>
    <collision><geometry><box size="0.02 0.2 0.02"/></geometry></collision>
    <visual><origin xyz="-0.025 0.09 0"/><geometry><box size="0.03 0.015 0.015"/></geometry><material name="metal"/></visual>
    <collision><origin xyz="-0.025 0.09 0"/><geometry><box size="0.03 0.015 0.015"/></geometry></collision>
    <visual><origin xyz="-0.025 -0.09 0"/><geometry><box size="0.03 0.015 0.015"/></geometry><material name="metal"/></visual>
    <collision><origin xyz="-0.025 -0.09 0"/><geometry><box size="0.03 0.015 0.015"/></geometry></collision>
  </link>
  <joint name="drawer_handle_joint" type="fixed">
    <parent link="drawer"/>
    <child link="drawer_handle"/>
    <origin xyz="0.25 0 0"/>
  </joint>
</robot>
