<?xml version="1.0"?>
<!-- The paper's planar arm (Table I; nldamp.model.planar.PAPER_ARM) as a URDF: three revolute joints about z,
     link i carries a point mass m_i at its end (mass at the link's end, a zero inertia tensor: a point mass,
     exactly), links 1.0, 0.8, 0.6 m, masses 10, 8, 6 kg, the tool frame "tool" at the last link's end.
     Gravity: a URDF has none, and the paper's acts along -y of the base. Load with gravity (0, -9.81, 0)
     (nldamp.model.robots.ROBOTS["paper"] does): the base frame then stays the planar arm's, so that pose,
     Jacobian and dynamics equal the closed form's term by term (tests/unit/test_spatial_model.py).
     Limits: the paper gives none; these are nldamp's planar defaults (nldamp/runtime/safety.py,
     SafetyLimits.make: |q| <= pi, |qd| <= 3 rad/s, |tau| <= 1000 N m). -->
<robot name="paper_arm">
  <link name="base"/>
  <link name="link1">
    <inertial><origin xyz="1.0 0 0"/><mass value="10.0"/><inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial>
  </link>
  <link name="link2">
    <inertial><origin xyz="0.8 0 0"/><mass value="8.0"/><inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial>
  </link>
  <link name="link3">
    <inertial><origin xyz="0.6 0 0"/><mass value="6.0"/><inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial>
  </link>
  <link name="tool"/>
  <joint name="joint1" type="revolute">
    <parent link="base"/><child link="link1"/><origin xyz="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" effort="1000" velocity="3"/>
  </joint>
  <joint name="joint2" type="revolute">
    <parent link="link1"/><child link="link2"/><origin xyz="1.0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" effort="1000" velocity="3"/>
  </joint>
  <joint name="joint3" type="revolute">
    <parent link="link2"/><child link="link3"/><origin xyz="0.8 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" effort="1000" velocity="3"/>
  </joint>
  <joint name="tool_joint" type="fixed">
    <parent link="link3"/><child link="tool"/><origin xyz="0.6 0 0"/>
  </joint>
</robot>
