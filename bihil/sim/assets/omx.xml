<!-- One 4-revolute-joint + gripper arm modelled on ROBOTIS' OpenMANIPULATOR-X (Dynamixel XM430-W350 servos).

Joints (all torque-driven): joint1 base yaw, joint2 shoulder pitch, joint3 elbow pitch, joint4 wrist pitch,
gripper (the left finger's slide; the right finger mirrors it through the equality below). Zero pose: every
link points straight up; a positive pitch tilts the arm forward (+x of the base). The site `tcp` is the tool
centre point between the finger pads. Names carry no prefix: bihil.sim.robot attaches one copy per arm
(leader/, follower/, left/leader/, ...) with mujoco.MjSpec.attach, and sets the contact bits and the group
there (a leader touches nothing and is hidden from the scene's cameras; a follower's gripper_cam is recorded).

Dimensions [m], masses [kg], limits [rad] / [m], armature [kg m^2] / [kg], damping [N m s/rad] / [N s/m],
frictionloss [N m] / [N], torque limits [N m] / [N]: the XM430-W350's stall torque, its rotor inertia
reflected through the gear (~1/353), which dominates the joint-space inertia. A few values are written with
all the digits that the arm's earlier generated MJCF carried (0.018000000000000002 = 0.014 + 0.004, ...),
so that a recording stays the same bytes. bihil.sim.robot.OmxArm reads the lengths and limits from here.
-->
<mujoco model="omx">
  <compiler angle="radian" autolimits="true"/>
  <default>
    <default class="omx">
      <geom solref="0.004 1" solimp="0.95 0.99 0.001"/>
      <joint type="hinge" axis="0 1 0"/>
      <default class="servo">
        <geom rgba="0.15 0.15 0.17 1"/>
      </default>
      <default class="link">
        <geom type="capsule" rgba="0.85 0.85 0.88 1"/>
      </default>
      <default class="pad">
        <geom type="box" size="0.008 0.003 0.02" rgba="0.2 0.2 0.2 1" mass="0.012" friction="1.5 0.01 0.001"
              condim="4"/>
      </default>
      <default class="finger">
        <joint type="slide" range="0.0 0.026"/>
      </default>
    </default>
  </default>
  <worldbody>
    <body name="base" childclass="omx">
      <geom class="servo" type="cylinder" size="0.035 0.008" pos="0 0 0.008" mass="0.3"/>
      <body name="link1" pos="0 0 0.016">
        <joint name="joint1" axis="0 0 1" range="-2.8 2.8" armature="0.008" damping="0.01" frictionloss="0.01"/>
        <geom class="servo" type="cylinder" size="0.018000000000000002 0.0305" pos="0 0 0.0305" mass="0.09"/>
        <body name="link2" pos="0 0 0.061">
          <joint name="joint2" range="-1.8 1.6" armature="0.008" damping="0.01" frictionloss="0.01"/>
          <geom class="link" fromto="0 0 0 0 0 0.13" size="0.014" mass="0.13"/>
          <body name="link3" pos="0 0 0.13">
            <joint name="joint3" range="-0.6 2.7" armature="0.006" damping="0.01" frictionloss="0.01"/>
            <geom class="link" fromto="0 0 0 0 0 0.124" size="0.0126" mass="0.12"/>
            <body name="link4" pos="0 0 0.124">
              <joint name="joint4" range="-2.4 2.4" armature="0.004" damping="0.008" frictionloss="0.008"/>
              <geom class="servo" type="capsule" fromto="0 0 0 0 0 0.075" size="0.011200000000000002" mass="0.06"/>
              <geom class="servo" type="box" size="0.012 0.03 0.008" pos="0 0 0.075" mass="0.04000000000000001"/>
              <site name="tcp" pos="0 0 0.105" size="0.004" rgba="1 0 0 0.5" group="4"/>
              <camera name="gripper_cam" pos="-0.035 0 0.03" xyaxes="0 -1 0 -1 0 0" fovy="80"/>
              <body name="finger_l" pos="0 0 0.105">
                <joint name="gripper" class="finger" axis="0 1 0" armature="0.05" damping="0.2" frictionloss="0.01"/>
                <geom name="pad_l" class="pad" pos="0 0.003 0"/>
              </body>
              <body name="finger_r" pos="0 0 0.105">
                <joint name="finger_r" class="finger" axis="0 -1 0" armature="0.005" damping="0.02"/>
                <geom name="pad_r" class="pad" pos="0 -0.003 0"/>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <equality>
    <joint joint1="finger_r" joint2="gripper" polycoef="0 1 0 0 0" solref="0.005 1"/>
  </equality>
  <actuator>
    <motor name="joint1" joint="joint1" gear="1" ctrlrange="-4.1 4.1"/>
    <motor name="joint2" joint="joint2" gear="1" ctrlrange="-4.1 4.1"/>
    <motor name="joint3" joint="joint3" gear="1" ctrlrange="-4.1 4.1"/>
    <motor name="joint4" joint="joint4" gear="1" ctrlrange="-4.1 4.1"/>
    <motor name="gripper" joint="gripper" gear="1" ctrlrange="-8.0 8.0"/>
  </actuator>
</mujoco>
