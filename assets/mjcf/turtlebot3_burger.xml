<!--
  TurtleBot3 Burger for aslam: a planar rigid body driven like a differential drive.

  Frame: the body origin is base_footprint (ground level, midway between the wheel
  contacts); +x forward, +z up. Dimensions and masses follow ROBOTIS' turtlebot3_burger
  URDF (base box 0.140 x 0.140 x 0.143 m at x = -0.032 m, wheels r = 0.033 m at
  y = +-0.080 m, LDS-01 at (-0.032, 0, 0.182) m); mass 0.997 kg
  (base 0.826, wheels 0.0285 each, LDS 0.114).

  Actuation (planar model, measured in docs/robot.md): the body rides on slide x, slide y
  and hinge yaw joints in the world frame, each driven by a stiff velocity servo
  (kv = 200 N s/m on x and y, 10 N m s/rad on yaw: 5 ms and 0.4 ms responses). Once per 0.1 s control
  step aslam.sim turns the command (v, w) into wheel speeds, applies the wheel speed limit,
  turns them back into (v, w) and writes the world-frame velocity along the chord of the
  arc (heading at mid-step, length scaled by sinc), so that at every control step the pose
  equals the ideal unicycle integration up to the servo lag. The servos are not force
  limited (a clamped force breaks the implicit integrator's damping term); kv bounds the
  push against a wall to kv * v (80 N at 0.4 m/s, about the motors' stall force).

  Collision: the plan-view footprint of the real robot: the base box and the two wheels
  (boxes with the wheels' side-view extent, exact against vertical walls). contype 2 /
  conaffinity 1 with condim 1 (frictionless): the robot touches obstacles (contype 1) and
  nothing else. priority 1 makes the robot's stiff contact (solref -20000 -300: 20 kN/m,
  about critically damped) govern every robot-obstacle contact, whatever the scene sets.
  The floor and the robot's visual geoms (group 1) have no contacts.
-->
<mujoco model="turtlebot3_burger">
  <default>
    <default class="tb3_collision">
      <geom contype="2" conaffinity="1" condim="1" priority="1" solref="-20000 -300" group="3" rgba="0.9 0.3 0.2 0.4"/>
    </default>
    <default class="tb3_visual">
      <geom contype="0" conaffinity="0" group="1" mass="0"/>
    </default>
  </default>
  <worldbody>
    <body name="base" pos="0 0 0">
      <joint name="x" type="slide" axis="1 0 0" damping="0"/>
      <joint name="y" type="slide" axis="0 1 0" damping="0"/>
      <joint name="yaw" type="hinge" axis="0 0 1" damping="0"/>
      <!-- collision geometry; masses here give the body its inertia -->
      <geom name="base_col" class="tb3_collision" type="box" size="0.070 0.070 0.0715"
            pos="-0.032 0 0.080" mass="0.826"/>
      <geom name="wheel_left_col" class="tb3_collision" type="box" size="0.033 0.009 0.033"
            pos="0 0.080 0.033" mass="0.0285"/>
      <geom name="wheel_right_col" class="tb3_collision" type="box" size="0.033 0.009 0.033"
            pos="0 -0.080 0.033" mass="0.0285"/>
      <geom name="lds_mass" class="tb3_collision" type="cylinder" size="0.035 0.0125"
            pos="-0.032 0 0.172" mass="0.114" contype="0" conaffinity="0"/>
      <!-- visuals -->
      <geom name="base_vis" class="tb3_visual" type="box" size="0.069 0.069 0.0715"
            pos="-0.032 0 0.080" rgba="0.15 0.15 0.15 1"/>
      <geom name="wheel_left_vis" class="tb3_visual" type="cylinder" size="0.033 0.009"
            pos="0 0.080 0.033" euler="90 0 0" rgba="0.1 0.1 0.1 1"/>
      <geom name="wheel_right_vis" class="tb3_visual" type="cylinder" size="0.033 0.009"
            pos="0 -0.080 0.033" euler="90 0 0" rgba="0.1 0.1 0.1 1"/>
      <geom name="lds_vis" class="tb3_visual" type="cylinder" size="0.035 0.0125"
            pos="-0.032 0 0.172" rgba="0.3 0.3 0.35 1"/>
      <!-- the lidar's optical centre: 180 deg scan in this site's x-y plane -->
      <site name="lidar" pos="-0.032 0 0.182"/>
    </body>
  </worldbody>
  <actuator>
    <velocity name="vx" joint="x" kv="200"/>
    <velocity name="vy" joint="y" kv="200"/>
    <velocity name="wz" joint="yaw" kv="10"/>
  </actuator>
</mujoco>
