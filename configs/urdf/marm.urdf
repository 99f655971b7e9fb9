<?xml version="1.0"?>
<!--
  MARM: three 6-DOF arms on a common fixed base (a central column), for the emulated robot.

  * Arms are mounted on top of the column (z = 1.0 m), 0.15 m off its axis, 120 degrees
    apart (arm 1 at 0 deg, arm 2 at 120 deg, arm 3 at 240 deg around z).
  * Zero pose: every arm stretches out horizontally, radially away from the column, so
    joints 2, 3 and 5 (horizontal axes) carry gravity; reach shoulder->tool tip ~1.5 m.
  * Joint arm{a}_joint{j} is driven by the CANopen drive with node id 10*a + j.
  * Masses/inertias are those of solid cylinders of the dimensions given per link.
  * arm{a}_ft_sensor hangs on a fixed joint at the flange and carries the tool
    (0.5 kg); a model builder merges it into arm{a}_link6. The 6-axis wrist FT sensor
    measures in this frame.
  * No <dynamics> tags: rotor armature and friction live in configs/marm.yaml
    (`actuators`), the drive model applies them (pinocchio's aba ignores URDF damping).
  * All moving joints are `revolute` (bounded), never `continuous`.
  Inertias are those of the stated shapes: change a mass or length, recompute them.
-->
<robot name="marm">

  <!-- central column: 40 kg, r 0.15 m, 1.0 m high (fixed to the world) -->
  <link name="base_link">
    <inertial>
      <origin xyz="0 0 0.5" rpy="0 0 0"/>
      <mass value="40"/>
      <inertia ixx="3.55833" ixy="0" ixz="0" iyy="3.55833" iyz="0" izz="0.45"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.5" rpy="0 0 0"/>
      <geometry><cylinder radius="0.15" length="1"/></geometry>
    </visual>
  </link>

  <!-- base IMU, 0.10 m above the floor on the column axis, axes aligned with the base -->
  <link name="imu_link">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.05"/>
      <inertia ixx="1e-05" ixy="0" ixz="0" iyy="1e-05" iyz="0" izz="1e-05"/>
    </inertial>
  </link>
  <joint name="imu_joint" type="fixed">
    <parent link="base_link"/>
    <child link="imu_link"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/>
  </joint>

  <!-- ======================= arm 1 (yaw 0 deg) ======================= -->
  <!-- shoulder yaw (vertical axis) -->
  <joint name="arm1_joint1" type="revolute">
    <parent link="base_link"/>
    <child link="arm1_link1"/>
    <origin xyz="0.15 0 1" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9" upper="2.9" velocity="2" effort="120"/>
  </joint>
  <!-- shoulder housing (vertical cylinder r 0.08 m, 0.16 m), 7.5 kg -->
  <link name="arm1_link1">
    <inertial>
      <origin xyz="0.05 0 0.08" rpy="0 0 0"/>
      <mass value="7.5"/>
      <inertia ixx="0.028" ixy="0" ixz="0" iyy="0.028" iyz="0" izz="0.024"/>
    </inertial>
    <visual>
      <origin xyz="0.05 0 0.08" rpy="0 0 0"/>
      <geometry><cylinder radius="0.08" length="0.16"/></geometry>
    </visual>
  </link>
  <!-- shoulder pitch (horizontal axis, gravity loaded) -->
  <joint name="arm1_joint2" type="revolute">
    <parent link="arm1_link1"/>
    <child link="arm1_link2"/>
    <origin xyz="0.1 0 0.16" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2" upper="2" velocity="2" effort="120"/>
  </joint>
  <!-- upper arm (tube r 0.055 m, 0.55 m), 6 kg -->
  <link name="arm1_link2">
    <inertial>
      <origin xyz="0.275 0 0" rpy="0 0 0"/>
      <mass value="6"/>
      <inertia ixx="0.009075" ixy="0" ixz="0" iyy="0.155788" iyz="0" izz="0.155788"/>
    </inertial>
    <visual>
      <origin xyz="0.275 0 0" rpy="0 1.570796 0"/>
      <geometry><cylinder radius="0.055" length="0.55"/></geometry>
    </visual>
  </link>
  <!-- elbow pitch (horizontal axis, gravity loaded) -->
  <joint name="arm1_joint3" type="revolute">
    <parent link="arm1_link2"/>
    <child link="arm1_link3"/>
    <origin xyz="0.55 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.6" upper="2.6" velocity="2.5" effort="60"/>
  </joint>
  <!-- forearm (tube r 0.045 m, 0.50 m), 4 kg -->
  <link name="arm1_link3">
    <inertial>
      <origin xyz="0.25 0 0" rpy="0 0 0"/>
      <mass value="4"/>
      <inertia ixx="0.00405" ixy="0" ixz="0" iyy="0.0853583" iyz="0" izz="0.0853583"/>
    </inertial>
    <visual>
      <origin xyz="0.25 0 0" rpy="0 1.570796 0"/>
      <geometry><cylinder radius="0.045" length="0.5"/></geometry>
    </visual>
  </link>
  <!-- wrist roll (along the forearm) -->
  <joint name="arm1_joint4" type="revolute">
    <parent link="arm1_link3"/>
    <child link="arm1_link4"/>
    <origin xyz="0.5 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-3" upper="3" velocity="3" effort="25"/>
  </joint>
  <!-- wrist 1 (r 0.045 m, 0.10 m), 1.5 kg -->
  <link name="arm1_link4">
    <inertial>
      <origin xyz="0.05 0 0" rpy="0 0 0"/>
      <mass value="1.5"/>
      <inertia ixx="0.00151875" ixy="0" ixz="0" iyy="0.00200938" iyz="0" izz="0.00200938"/>
    </inertial>
    <visual>
      <origin xyz="0.05 0 0" rpy="0 1.570796 0"/>
      <geometry><cylinder radius="0.045" length="0.1"/></geometry>
    </visual>
  </link>
  <!-- wrist pitch (horizontal axis) -->
  <joint name="arm1_joint5" type="revolute">
    <parent link="arm1_link4"/>
    <child link="arm1_link5"/>
    <origin xyz="0.1 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2" upper="2" velocity="3" effort="25"/>
  </joint>
  <!-- wrist 2 (r 0.04 m, 0.08 m), 1 kg -->
  <link name="arm1_link5">
    <inertial>
      <origin xyz="0.04 0 0" rpy="0 0 0"/>
      <mass value="1"/>
      <inertia ixx="0.0008" ixy="0" ixz="0" iyy="0.000933333" iyz="0" izz="0.000933333"/>
    </inertial>
    <visual>
      <origin xyz="0.04 0 0" rpy="0 1.570796 0"/>
      <geometry><cylinder radius="0.04" length="0.08"/></geometry>
    </visual>
  </link>
  <!-- flange roll -->
  <joint name="arm1_joint6" type="revolute">
    <parent link="arm1_link5"/>
    <child link="arm1_link6"/>
    <origin xyz="0.08 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-3" upper="3" velocity="3" effort="25"/>
  </joint>
  <!-- flange (r 0.035 m, 0.05 m), 0.8 kg -->
  <link name="arm1_link6">
    <inertial>
      <origin xyz="0.025 0 0" rpy="0 0 0"/>
      <mass value="0.8"/>
      <inertia ixx="0.00049" ixy="0" ixz="0" iyy="0.000411667" iyz="0" izz="0.000411667"/>
    </inertial>
    <visual>
      <origin xyz="0.025 0 0" rpy="0 1.570796 0"/>
      <geometry><cylinder radius="0.035" length="0.05"/></geometry>
    </visual>
  </link>
  <!-- wrist FT sensor frame at the flange face; the link carries the tool: 0.5 kg,
       cylinder r 0.04 m, 0.12 m, centre of mass 0.06 m out along x -->
  <joint name="arm1_ft_joint" type="fixed">
    <parent link="arm1_link6"/>
    <child link="arm1_ft_sensor"/>
    <origin xyz="0.05 0 0" rpy="0 0 0"/>
  </joint>
  <link name="arm1_ft_sensor">
    <inertial>
      <origin xyz="0.06 0 0" rpy="0 0 0"/>
      <mass value="0.5"/>
      <inertia ixx="0.0004" ixy="0" ixz="0" iyy="0.0008" iyz="0" izz="0.0008"/>
    </inertial>
    <visual>
      <origin xyz="0.06 0 0" rpy="0 1.570796 0"/>
      <geometry><cylinder radius="0.04" length="0.12"/></geometry>
    </visual>
  </link>

  <!-- ======================= arm 2 (yaw 120 deg) ======================= -->
  <!-- shoulder yaw (vertical axis) -->
  <joint name="arm2_joint1" type="revolute">
    <parent link="base_link"/>
    <child link="arm2_link1"/>
    <origin xyz="-0.075 0.129904 1" rpy="0 0 2.0944"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9" upper="2.9" velocity="2" effort="120"/>
  </joint>
  <!-- shoulder housing (vertical cylinder r 0.08 m, 0.16 m), 7.5 kg -->
  <link name="arm2_link1">
    <inertial>
      <origin xyz="0.05 0 0.08" rpy="0 0 0"/>
      <mass value="7.5"/>
      <inertia ixx="0.028" ixy="0" ixz="0" iyy="0.028" iyz="0" izz="0.024"/>
    </inertial>
    <visual>
      <origin xyz="0.05 0 0.08" rpy="0 0 0"/>
      <geometry><cylinder radius="0.08" length="0.16"/></geometry>
    </visual>
  </link>
  <!-- shoulder pitch (horizontal axis, gravity loaded) -->
  <joint name="arm2_joint2" type="revolute">
    <parent link="arm2_link1"/>
    <child link="arm2_link2"/>
    <origin xyz="0.1 0 0.16" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2" upper="2" velocity="2" effort="120"/>
  </joint>
  <!-- upper arm (tube r 0.055 m, 0.55 m), 6 kg -->
  <link name="arm2_link2">
    <inertial>
      <origin xyz="0.275 0 0" rpy="0 0 0"/>
      <mass value="6"/>
      <inertia ixx="0.009075" ixy="0" ixz="0" iyy="0.155788" iyz="0" izz="0.155788"/>
    </inertial>
    <visual>
      <origin xyz="0.275 0 0" rpy="0 1.570796 0"/>
      <geometry><cylinder radius="0.055" length="0.55"/></geometry>
    </visual>
  </link>
  <!-- elbow pitch (horizontal axis, gravity loaded) -->
  <joint name="arm2_joint3" type="revolute">
    <parent link="arm2_link2"/>
    <child link="arm2_link3"/>
    <origin xyz="0.55 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.6" upper="2.6" velocity="2.5" effort="60"/>
  </joint>
  <!-- forearm (tube r 0.045 m, 0.50 m), 4 kg -->
  <link name="arm2_link3">
    <inertial>
      <origin xyz="0.25 0 0" rpy="0 0 0"/>
      <mass value="4"/>
      <inertia ixx="0.00405" ixy="0" ixz="0" iyy="0.0853583" iyz="0" izz="0.0853583"/>
    </inertial>
    <visual>
      <origin xyz="0.25 0 0" rpy="0 1.570796 0"/>
      <geometry><cylinder radius="0.045" length="0.5"/></geometry>
    </visual>
  </link>
  <!-- wrist roll (along the forearm) -->
  <joint name="arm2_joint4" type="revolute">
    <parent link="arm2_link3"/>
    <child link="arm2_link4"/>
    <origin xyz="0.5 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-3" upper="3" velocity="3" effort="25"/>
  </joint>
  <!-- wrist 1 (r 0.045 m, 0.10 m), 1.5 kg -->
  <link name="arm2_link4">
    <inertial>
      <origin xyz="0.05 0 0" rpy="0 0 0"/>
      <mass value="1.5"/>
      <inertia ixx="0.00151875" ixy="0" ixz="0" iyy="0.00200938" iyz="0" izz="0.00200938"/>
    </inertial>
    <visual>
      <origin xyz="0.05 0 0" rpy="0 1.570796 0"/>
      <geometry><cylinder radius="0.045" length="0.1"/></geometry>
    </visual>
  </link>
  <!-- wrist pitch (horizontal axis) -->
  <joint name="arm2_joint5" type="revolute">
    <parent link="arm2_link4"/>
    <child link="arm2_link5"/>
    <origin xyz="0.1 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2" upper="2" velocity="3" effort="25"/>
  </joint>
  <!-- wrist 2 (r 0.04 m, 0.08 m), 1 kg -->
  <link name="arm2_link5">
    <inertial>
      <origin xyz="0.04 0 0" rpy="0 0 0"/>
      <mass value="1"/>
      <inertia ixx="0.0008" ixy="0" ixz="0" iyy="0.000933333" iyz="0" izz="0.000933333"/>
    </inertial>
    <visual>
      <origin xyz="0.04 0 0" rpy="0 1.570796 0"/>
      <geometry><cylinder radius="0.04" length="0.08"/></geometry>
    </visual>
  </link>
  <!-- flange roll -->
  <joint name="arm2_joint6" type="revolute">
    <parent link="arm2_link5"/>
    <child link="arm2_link6"/>
    <origin xyz="0.08 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-3" upper="3" velocity="3" effort="25"/>
  </joint>
  <!-- flange (r 0.035 m, 0.05 m), 0.8 kg -->
  <link name="arm2_link6">
    <inertial>
      <origin xyz="0.025 0 0" rpy="0 0 0"/>
      <mass value="0.8"/>
      <inertia ixx="0.00049" ixy="0" ixz="0" iyy="0.000411667" iyz="0" izz="0.000411667"/>
    </inertial>
    <visual>
      <origin xyz="0.025 0 0" rpy="0 1.570796 0"/>
      <geometry><cylinder radius="0.035" length="0.05"/></geometry>
    </visual>
  </link>
  <!-- wrist FT sensor frame at the flange face; the link carries the tool: 0.5 kg,
       cylinder r 0.04 m, 0.12 m, centre of mass 0.06 m out along x -->
  <joint name="arm2_ft_joint" type="fixed">
    <parent link="arm2_link6"/>
    <child link="arm2_ft_sensor"/>
    <origin xyz="0.05 0 0" rpy="0 0 0"/>
  </joint>
  <link name="arm2_ft_sensor">
    <inertial>
      <origin xyz="0.06 0 0" rpy="0 0 0"/>
      <mass value="0.5"/>
      <inertia ixx="0.0004" ixy="0" ixz="0" iyy="0.0008" iyz="0" izz="0.0008"/>
    </inertial>
    <visual>
      <origin xyz="0.06 0 0" rpy="0 1.570796 0"/>
      <geometry><cylinder radius="0.04" length="0.12"/></geometry>
    </visual>
  </link>

  <!-- ======================= arm 3 (yaw 240 deg) ======================= -->
  <!-- shoulder yaw (vertical axis) -->
  <joint name="arm3_joint1" type="revolute">
    <parent link="base_link"/>
    <child link="arm3_link1"/>
    <origin xyz="-0.075 -0.129904 1" rpy="0 0 4.18879"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9" upper="2.9" velocity="2" effort="120"/>
  </joint>
  <!-- shoulder housing (vertical cylinder r 0.08 m, 0.16 m), 7.5 kg -->
  <link name="arm3_link1">
    <inertial>
      <origin xyz="0.05 0 0.08" rpy="0 0 0"/>
      <mass value="7.5"/>
      <inertia ixx="0.028" ixy="0" ixz="0" iyy="0.028" iyz="0" izz="0.024"/>
    </inertial>
    <visual>
      <origin xyz="0.05 0 0.08" rpy="0 0 0"/>
      <geometry><cylinder radius="0.08" length="0.16"/></geometry>
    </visual>
  </link>
  <!-- shoulder pitch (horizontal axis, gravity loaded) -->
  <joint name="arm3_joint2" type="revolute">
    <parent link="arm3_link1"/>
    <child link="arm3_link2"/>
    <origin xyz="0.1 0 0.16" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2" upper="2" velocity="2" effort="120"/>
  </joint>
  <!-- upper arm (tube r 0.055 m, 0.55 m), 6 kg -->
  <link name="arm3_link2">
    <inertial>
      <origin xyz="0.275 0 0" rpy="0 0 0"/>
      <mass value="6"/>
      <inertia ixx="0.009075" ixy="0" ixz="0" iyy="0.155788" iyz="0" izz="0.155788"/>
    </inertial>
    <visual>
      <origin xyz="0.275 0 0" rpy="0 1.570796 0"/>
      <geometry><cylinder radius="0.055" length="0.55"/></geometry>
    </visual>
  </link>
  <!-- elbow pitch (horizontal axis, gravity loaded) -->
  <joint name="arm3_joint3" type="revolute">
    <parent link="arm3_link2"/>
    <child link="arm3_link3"/>
    <origin xyz="0.55 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.6" upper="2.6" velocity="2.5" effort="60"/>
  </joint>
  <!-- forearm (tube r 0.045 m, 0.50 m), 4 kg -->
  <link name="arm3_link3">
    <inertial>
      <origin xyz="0.25 0 0" rpy="0 0 0"/>
      <mass value="4"/>
      <inertia ixx="0.00405" ixy="0" ixz="0" iyy="0.0853583" iyz="0" izz="0.0853583"/>
    </inertial>
    <visual>
      <origin xyz="0.25 0 0" rpy="0 1.570796 0"/>
      <geometry><cylinder radius="0.045" length="0.5"/></geometry>
    </visual>
  </link>
  <!-- wrist roll (along the forearm) -->
  <joint name="arm3_joint4" type="revolute">
    <parent link="arm3_link3"/>
    <child link="arm3_link4"/>
    <origin xyz="0.5 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-3" upper="3" velocity="3" effort="25"/>
  </joint>
  <!-- wrist 1 (r 0.045 m, 0.10 m), 1.5 kg -->
  <link name="arm3_link4">
    <inertial>
      <origin xyz="0.05 0 0" rpy="0 0 0"/>
      <mass value="1.5"/>
      <inertia ixx="0.00151875" ixy="0" ixz="0" iyy="0.00200938" iyz="0" izz="0.00200938"/>
    </inertial>
    <visual>
      <origin xyz="0.05 0 0" rpy="0 1.570796 0"/>
      <geometry><cylinder radius="0.045" length="0.1"/></geometry>
    </visual>
  </link>
  <!-- wrist pitch (horizontal axis) -->
  <joint name="arm3_joint5" type="revolute">
    <parent link="arm3_link4"/>
    <child link="arm3_link5"/>
    <origin xyz="0.1 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2" upper="2" velocity="3" effort="25"/>
  </joint>
  <!-- wrist 2 (r 0.04 m, 0.08 m), 1 kg -->
  <link name="arm3_link5">
    <inertial>
      <origin xyz="0.04 0 0" rpy="0 0 0"/>
      <mass value="1"/>
      <inertia ixx="0.0008" ixy="0" ixz="0" iyy="0.000933333" iyz="0" izz="0.000933333"/>
    </inertial>
    <visual>
      <origin xyz="0.04 0 0" rpy="0 1.570796 0"/>
      <geometry><cylinder radius="0.04" length="0.08"/></geometry>
    </visual>
  </link>
  <!-- flange roll -->
  <joint name="arm3_joint6" type="revolute">
    <parent link="arm3_link5"/>
    <child link="arm3_link6"/>
    <origin xyz="0.08 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-3" upper="3" velocity="3" effort="25"/>
  </joint>
  <!-- flange (r 0.035 m, 0.05 m), 0.8 kg -->
  <link name="arm3_link6">
    <inertial>
      <origin xyz="0.025 0 0" rpy="0 0 0"/>
      <mass value="0.8"/>
      <inertia ixx="0.00049" ixy="0" ixz="0" iyy="0.000411667" iyz="0" izz="0.000411667"/>
    </inertial>
    <visual>
      <origin xyz="0.025 0 0" rpy="0 1.570796 0"/>
      <geometry><cylinder radius="0.035" length="0.05"/></geometry>
    </visual>
  </link>
  <!-- wrist FT sensor frame at the flange face; the link carries the tool: 0.5 kg,
       cylinder r 0.04 m, 0.12 m, centre of mass 0.06 m out along x -->
  <joint name="arm3_ft_joint" type="fixed">
    <parent link="arm3_link6"/>
    <child link="arm3_ft_sensor"/>
    <origin xyz="0.05 0 0" rpy="0 0 0"/>
  </joint>
  <link name="arm3_ft_sensor">
    <inertial>
      <origin xyz="0.06 0 0" rpy="0 0 0"/>
      <mass value="0.5"/>
      <inertia ixx="0.0004" ixy="0" ixz="0" iyy="0.0008" iyz="0" izz="0.0008"/>
    </inertial>
    <visual>
      <origin xyz="0.06 0 0" rpy="0 1.570796 0"/>
      <geometry><cylinder radius="0.04" length="0.12"/></geometry>
    </visual>
  </link>

</robot>
