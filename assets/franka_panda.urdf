<?xml version="1.0"?>
<!--
  Franka Emika Panda with the Franka hand, written for liftrl from published data only
  (no meshes are shipped). See ../simworker/src/robot.rs for how it is loaded.

  Kinematics: Franka's published Craig (modified) DH parameters (a, d, alpha) per joint,
    J1 (0, 0.333, 0)        J2 (0, 0, -pi/2)      J3 (0, 0.316, pi/2)   J4 (0.0825, 0, pi/2)
    J5 (-0.0825, 0.384, -pi/2)  J6 (0, 0, pi/2)   J7 (0.088, 0, pi/2)   flange d = 0.107.
  Craig's convention places joint i's frame at RotX(alpha) * TransX(a) * TransZ(d) in frame i-1
  (theta_i about the new z), so each joint origin below is
    xyz = (a, -d sin(alpha), d cos(alpha)),  rpy = (alpha, 0, 0),  axis = z.
  The hand is turned -pi/4 about the flange z; the fingers are prismatic (0 to 0.04 m each),
  mounted 0.0584 m from the hand origin; panda_hand_tcp is the point Isaac Lab uses as the
  end effector (hand origin + 0.1034 m along the hand z).

  Limits: joint ranges and velocity limits from Franka's datasheet; effort limits as Isaac Lab's
  actuators (87 N m joints 1-4, 12 N m joints 5-7, 200 N per finger).

  Masses: links 1-7 from Gaz et al. 2019 (4.97, 0.65, 3.23, 3.59, 1.23, 1.67, 0.74 kg), hand
  0.73 kg, fingers 0.015 kg, base 0.629 kg. Without published geometry the inertias are those of
  a solid body of that mass with the link's collision shape (capsule, cylinder or box), centred
  on the shape; they are plausible, not identified.

  Collision shapes are primitives sized to the real links (radius 4.5-7 cm). The finger pads are
  boxes whose inner faces sit at the finger joint origin, so the gap between the pads is exactly
  the sum of the two finger joint positions (0.08 m fully open).
-->
<robot name="panda">
  <link name="panda_link0">
    <inertial>
      <origin xyz="0 0 0.07" rpy="0 0 0"/>
      <mass value="0.629"/>
      <inertia ixx="1.7979e-03" ixy="0" ixz="0" iyy="1.7979e-03" iyz="0" izz="1.5411e-03"/>
    </inertial>
    <collision name="base">
      <origin xyz="0 0 0.07" rpy="0 0 0"/>
      <geometry><cylinder radius="0.07" length="0.14"/></geometry>
    </collision>
  </link>

  <joint name="panda_joint1" type="revolute">
    <origin xyz="0 0 0.333" rpy="0 0 0"/>
    <parent link="panda_link0"/>
    <child link="panda_link1"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" effort="87" velocity="2.175"/>
  </joint>
  <link name="panda_link1">
    <inertial>
      <origin xyz="0 0 -0.1" rpy="0 0 0"/>
      <mass value="4.97"/>
      <inertia ixx="1.5589e-02" ixy="0" ixz="0" iyy="1.5589e-02" iyz="0" izz="8.0514e-03"/>
    </inertial>
    <collision name="shoulder">
      <origin xyz="0 0 -0.1" rpy="0 0 0"/>
      <geometry><capsule radius="0.06" length="0.08"/></geometry>
    </collision>
  </link>

  <joint name="panda_joint2" type="revolute">
    <origin xyz="0 0 0" rpy="-1.5707963267948966 0 0"/>
    <parent link="panda_link1"/>
    <child link="panda_link2"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.7628" upper="1.7628" effort="87" velocity="2.175"/>
  </joint>
  <link name="panda_link2">
    <inertial>
      <origin xyz="0 -0.06 0" rpy="0 0 0"/>
      <mass value="0.65"/>
      <inertia ixx="2.8314e-03" ixy="0" ixz="0" iyy="1.0764e-03" iyz="0" izz="2.8314e-03"/>
    </inertial>
    <collision name="upper_arm_low">
      <origin xyz="0 -0.06 0" rpy="1.5707963267948966 0 0"/>
      <geometry><capsule radius="0.06" length="0.12"/></geometry>
    </collision>
  </link>

  <joint name="panda_joint3" type="revolute">
    <origin xyz="0 -0.316 0" rpy="1.5707963267948966 0 0"/>
    <parent link="panda_link2"/>
    <child link="panda_link3"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" effort="87" velocity="2.175"/>
  </joint>
  <link name="panda_link3">
    <inertial>
      <origin xyz="0 0 -0.075" rpy="0 0 0"/>
      <mass value="3.23"/>
      <inertia ixx="1.7575e-02" ixy="0" ixz="0" iyy="1.7575e-02" iyz="0" izz="5.4095e-03"/>
    </inertial>
    <collision name="upper_arm_high">
      <origin xyz="0 0 -0.075" rpy="0 0 0"/>
      <geometry><capsule radius="0.06" length="0.15"/></geometry>
    </collision>
  </link>

  <joint name="panda_joint4" type="revolute">
    <origin xyz="0.0825 0 0" rpy="1.5707963267948966 0 0"/>
    <parent link="panda_link3"/>
    <child link="panda_link4"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.0718" upper="-0.0698" effort="87" velocity="2.175"/>
  </joint>
  <link name="panda_link4">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="3.59"/>
      <inertia ixx="1.3334e-02" ixy="0" ixz="0" iyy="1.3334e-02" iyz="0" izz="5.8876e-03"/>
    </inertial>
    <collision name="elbow">
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><capsule radius="0.06" length="0.10"/></geometry>
    </collision>
  </link>

  <joint name="panda_joint5" type="revolute">
    <origin xyz="-0.0825 0.384 0" rpy="-1.5707963267948966 0 0"/>
    <parent link="panda_link4"/>
    <child link="panda_link5"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" effort="12" velocity="2.61"/>
  </joint>
  <link name="panda_link5">
    <inertial>
      <origin xyz="0 0 -0.18" rpy="0 0 0"/>
      <mass value="1.23"/>
      <inertia ixx="1.1153e-02" ixy="0" ixz="0" iyy="1.1153e-02" iyz="0" izz="1.7733e-03"/>
    </inertial>
    <collision name="forearm">
      <origin xyz="0 0 -0.18" rpy="0 0 0"/>
      <geometry><capsule radius="0.055" length="0.24"/></geometry>
    </collision>
  </link>

  <joint name="panda_joint6" type="revolute">
    <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
    <parent link="panda_link5"/>
    <child link="panda_link6"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.0175" upper="3.7525" effort="12" velocity="2.61"/>
  </joint>
  <link name="panda_link6">
    <inertial>
      <origin xyz="0.044 0 0" rpy="0 0 0"/>
      <mass value="1.67"/>
      <inertia ixx="1.9075e-03" ixy="0" ixz="0" iyy="4.5082e-03" iyz="0" izz="4.5082e-03"/>
    </inertial>
    <collision name="wrist">
      <origin xyz="0.044 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><capsule radius="0.05" length="0.088"/></geometry>
    </collision>
  </link>

  <joint name="panda_joint7" type="revolute">
    <origin xyz="0.088 0 0" rpy="1.5707963267948966 0 0"/>
    <parent link="panda_link6"/>
    <child link="panda_link7"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" effort="12" velocity="2.61"/>
  </joint>
  <link name="panda_link7">
    <inertial>
      <origin xyz="0 0 0.04" rpy="0 0 0"/>
      <mass value="0.74"/>
      <inertia ixx="1.0263e-03" ixy="0" ixz="0" iyy="1.0263e-03" iyz="0" izz="6.5934e-04"/>
    </inertial>
    <collision name="flange">
      <origin xyz="0 0 0.04" rpy="0 0 0"/>
      <geometry><capsule radius="0.045" length="0.04"/></geometry>
    </collision>
  </link>

  <joint name="panda_joint8" type="fixed">
    <origin xyz="0 0 0.107" rpy="0 0 0"/>
    <parent link="panda_link7"/>
    <child link="panda_link8"/>
  </joint>
  <link name="panda_link8"/>

  <joint name="panda_hand_joint" type="fixed">
    <origin xyz="0 0 0" rpy="0 0 -0.7853981633974483"/>
    <parent link="panda_link8"/>
    <child link="panda_hand"/>
  </joint>
  <link name="panda_hand">
    <inertial>
      <origin xyz="0 0 0.03" rpy="0 0 0"/>
      <mass value="0.73"/>
      <inertia ixx="2.6523e-03" ixy="0" ixz="0" iyy="4.3800e-04" iyz="0" izz="2.6523e-03"/>
    </inertial>
    <collision name="hand">
      <origin xyz="0 0 0.03" rpy="0 0 0"/>
      <geometry><box size="0.06 0.2 0.06"/></geometry>
    </collision>
  </link>

  <joint name="panda_hand_tcp_joint" type="fixed">
    <origin xyz="0 0 0.1034" rpy="0 0 0"/>
    <parent link="panda_hand"/>
    <child link="panda_hand_tcp"/>
  </joint>
  <link name="panda_hand_tcp"/>

  <joint name="panda_finger_joint1" type="prismatic">
    <origin xyz="0 0 0.0584" rpy="0 0 0"/>
    <parent link="panda_hand"/>
    <child link="panda_leftfinger"/>
    <axis xyz="0 1 0"/>
    <limit lower="0.0" upper="0.04" effort="200" velocity="0.2"/>
  </joint>
  <link name="panda_leftfinger">
    <inertial>
      <origin xyz="0 0.006 0.0285" rpy="0 0 0"/>
      <mass value="0.015"/>
      <inertia ixx="4.2413e-06" ixy="0" ixz="0" iyy="4.5613e-06" iyz="0" izz="6.8000e-07"/>
    </inertial>
    <collision name="pad">
      <origin xyz="0 0.006 0.0285" rpy="0 0 0"/>
      <geometry><box size="0.02 0.012 0.057"/></geometry>
    </collision>
  </link>

  <joint name="panda_finger_joint2" type="prismatic">
    <origin xyz="0 0 0.0584" rpy="0 0 0"/>
    <parent link="panda_hand"/>
    <child link="panda_rightfinger"/>
    <axis xyz="0 -1 0"/>
    <limit lower="0.0" upper="0.04" effort="200" velocity="0.2"/>
    <mimic joint="panda_finger_joint1" multiplier="1" offset="0"/>
  </joint>
  <link name="panda_rightfinger">
    <inertial>
      <origin xyz="0 -0.006 0.0285" rpy="0 0 0"/>
      <mass value="0.015"/>
      <inertia ixx="4.2413e-06" ixy="0" ixz="0" iyy="4.5613e-06" iyz="0" izz="6.8000e-07"/>
    </inertial>
    <collision name="pad">
      <origin xyz="0 -0.006 0.0285" rpy="0 0 0"/>
      <geometry><box size="0.02 0.012 0.057"/></geometry>
    </collision>
  </link>
</robot>
