<?xml version="1.0"?>
<!-- bullet_cbf full-size car: 1500 kg chassis box 4.5 x 1.8 x 0.6 m with its centre
     0.55 m above the road, wheelbase 2.7 m, track 1.55 m, wheels r = 0.32 m, 20 kg.
     Wheels collide as SPHERES (visual: cylinders): four-wheel pybullet cars with
     cylinder colliders snap to the world axes and brake too long (see DESIGN.md).
     Front wheels hang on steering hinges (revolute about z). -->
<robot name="bullet_cbf_car">
  <material name="body"><color rgba="0.8 0.2 0.2 1"/></material>
  <material name="tyre"><color rgba="0.05 0.05 0.05 1"/></material>
  <link name="chassis">
    <inertial><origin xyz="0 0 0"/><mass value="1500.0"/>
      <inertia ixx="450.000" ixy="0" ixz="0" iyy="2576.250" iyz="0" izz="2936.250"/></inertial>
    <visual><geometry><box size="4.5 1.8 0.6"/></geometry><material name="body"/></visual>
    <visual><origin xyz="-0.3 0 0.55"/><geometry><box size="2.2 1.6 0.5"/></geometry><material name="body"/></visual>
    <collision><geometry><box size="4.5 1.8 0.6"/></geometry></collision>
  </link>
  <link name="front_left_hinge">
    <inertial><mass value="5"/><inertia ixx="0.05" ixy="0" ixz="0" iyy="0.05" iyz="0" izz="0.05"/></inertial>
  </link>
  <joint name="front_left_steer" type="revolute">
    <parent link="chassis"/><child link="front_left_hinge"/>
    <origin xyz="1.35 0.775 -0.23000000000000004"/><axis xyz="0 0 1"/>
    <limit lower="-0.6" upper="0.6" effort="5000" velocity="1.5"/>
  </joint>
  <link name="front_left_wheel">
    <inertial><mass value="20.0"/>
      <inertia ixx="0.5927" ixy="0" ixz="0" iyy="1.0240" iyz="0" izz="0.5927"/></inertial>
    <visual><origin rpy="1.5708 0 0"/><geometry><cylinder radius="0.32" length="0.22"/></geometry><material name="tyre"/></visual>
    <collision><geometry><sphere radius="0.32"/></geometry></collision>
  </link>
  <joint name="front_left_axle" type="continuous">
    <parent link="front_left_hinge"/><child link="front_left_wheel"/>
    <origin xyz="0 0 0"/><axis xyz="0 1 0"/>
  </joint>
  <link name="front_right_hinge">
    <inertial><mass value="5"/><inertia ixx="0.05" ixy="0" ixz="0" iyy="0.05" iyz="0" izz="0.05"/></inertial>
  </link>
  <joint name="front_right_steer" type="revolute">
    <parent link="chassis"/><child link="front_right_hinge"/>
    <origin xyz="1.35 -0.775 -0.23000000000000004"/><axis xyz="0 0 1"/>
    <limit lower="-0.6" upper="0.6" effort="5000" velocity="1.5"/>
  </joint>
  <link name="front_right_wheel">
    <inertial><mass value="20.0"/>
      <inertia ixx="0.5927" ixy="0" ixz="0" iyy="1.0240" iyz="0" izz="0.5927"/></inertial>
    <visual><origin rpy="1.5708 0 0"/><geometry><cylinder radius="0.32" length="0.22"/></geometry><material name="tyre"/></visual>
    <collision><geometry><sphere radius="0.32"/></geometry></collision>
  </link>
  <joint name="front_right_axle" type="continuous">
    <parent link="front_right_hinge"/><child link="front_right_wheel"/>
    <origin xyz="0 0 0"/><axis xyz="0 1 0"/>
  </joint>
  <link name="rear_left_wheel">
    <inertial><mass value="20.0"/>
      <inertia ixx="0.5927" ixy="0" ixz="0" iyy="1.0240" iyz="0" izz="0.5927"/></inertial>
    <visual><origin rpy="1.5708 0 0"/><geometry><cylinder radius="0.32" length="0.22"/></geometry><material name="tyre"/></visual>
    <collision><geometry><sphere radius="0.32"/></geometry></collision>
  </link>
  <joint name="rear_left_axle" type="continuous">
    <parent link="chassis"/><child link="rear_left_wheel"/>
    <origin xyz="-1.35 0.775 -0.23000000000000004"/><axis xyz="0 1 0"/>
  </joint>
  <link name="rear_right_wheel">
    <inertial><mass value="20.0"/>
      <inertia ixx="0.5927" ixy="0" ixz="0" iyy="1.0240" iyz="0" izz="0.5927"/></inertial>
    <visual><origin rpy="1.5708 0 0"/><geometry><cylinder radius="0.32" length="0.22"/></geometry><material name="tyre"/></visual>
    <collision><geometry><sphere radius="0.32"/></geometry></collision>
  </link>
  <joint name="rear_right_axle" type="continuous">
    <parent link="chassis"/><child link="rear_right_wheel"/>
    <origin xyz="-1.35 -0.775 -0.23000000000000004"/><axis xyz="0 1 0"/>
  </joint>
</robot>
