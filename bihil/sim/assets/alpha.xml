<!--
  One ALPHA-alpha arm: 6 revolute joints + a parallel gripper, built (like the real robot) from
  OpenMANIPULATOR-X / SARA parts driven by Dynamixel servos. Every joint is torque-driven (<motor>): the
  bilateral controller commands torque at 1 kHz, as on the real servos' current mode.

  Link lengths are not published; these follow the parts: a 0.102 m shoulder (base plate + XM540 bracket),
  a 0.200 m upper arm with the OpenMANIPULATOR-X's forward elbow offset (0.030 m), a 0.200 m forearm with a
  roll joint in it, and 0.130 m from the wrist pitch axis to the point between the finger pads (the tcp):
  a reach of about 0.53 m from the shoulder. The wrist roll turns a full revolution (the servo's position range),
  so a top-down grasp is reachable at any yaw. Shoulder and elbow carry XM540-W270 servos (10.6 N m stall at
  12 V, limited here to 10 N m), the forearm roll, wrist pitch and wrist roll XM430-W350 (4.1 N m), the
  gripper an XM430 on a rack (limited to 10 N at the fingers).

  Zero pose: every link points straight up (+z); a positive shoulder / elbow / wrist pitch tilts the arm
  forward (+x of the base). The tcp frame: z along the fingers (the approach direction), y the direction
  in which the left finger opens. Bodies carry explicit inertials (servo + bracket masses); the geoms are
  primitives, in a `visual` class (group 2, no contact) and a `collision` class (group 3).

  The right finger mirrors the left through a joint equality: one gripper DOF, as the rack-and-pinion
  gripper. The world builder (bihil/sim/bimanual.py) attaches copies with prefixes and sets the contact
  bits; here the collision class collides with everything.
-->
<mujoco model="alpha">
  <compiler angle="radian" autolimits="true"/>

  <default>
    <default class="alpha">
      <joint axis="0 1 0" limited="true"/>
      <site group="4" size="0.004" rgba="1 0 0 0.5"/>
      <!-- Shoulder and elbow servos. Armature: the rotor inertia reflected through the 272.5:1 gear,
           larger than the XM430's (bigger rotor, smaller ratio); damping and dry friction of the gear train. -->
      <default class="xm540">
        <joint armature="0.012" damping="0.02" frictionloss="0.02"/>
        <motor ctrlrange="-10 10"/>
      </default>
      <!-- Forearm roll, wrist pitch, wrist roll: as the OpenMANIPULATOR-X joints (bihil/sim/arm.py). -->
      <default class="xm430">
        <joint armature="0.008" damping="0.01" frictionloss="0.01"/>
        <motor ctrlrange="-4.1 4.1"/>
        <default class="xm430_roll">
          <joint axis="0 0 1" armature="0.006" damping="0.008" frictionloss="0.008"/>
        </default>
      </default>
      <!-- The gripper: a slide per finger [m], force [N]. The rack's reflected inertia dominates. -->
      <default class="finger">
        <joint type="slide" range="0 0.037" armature="0.05" damping="0.2" frictionloss="0.01"/>
        <motor ctrlrange="-10 10"/>
        <default class="finger_mirror">
          <joint axis="0 -1 0" armature="0.005" damping="0.02" frictionloss="0"/>
        </default>
      </default>
      <default class="visual">
        <geom contype="0" conaffinity="0" group="2" density="0" rgba="0.85 0.85 0.88 1"/>
        <default class="visual_servo">
          <geom rgba="0.15 0.15 0.17 1"/>
        </default>
      </default>
      <default class="collision">
        <!-- Stiff contacts as in the balls scene (time constant 4 ms = 4 steps at 1 kHz: stable, and an object
             sinks well under a millimetre into the pads). -->
        <geom group="3" density="0" condim="3" friction="1 0.005 0.0001" solref="0.004 1" solimp="0.95 0.99 0.001"/>
        <!-- Finger pads: high friction with torsional and rolling terms (condim 4) so a pinched object
             does not spin about the grasp axis. -->
        <default class="pad">
          <geom type="box" size="0.010 0.003 0.020" condim="4" friction="1.5 0.01 0.001" rgba="0.2 0.2 0.2 1"
                group="2"/>
        </default>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="base" childclass="alpha">
      <inertial pos="0 0 0.012" mass="0.45" diaginertia="0.0004 0.0004 0.0006"/>
      <geom name="base_plate" class="visual_servo" type="cylinder" size="0.050 0.012" pos="0 0 0.012"/>
      <geom class="collision" type="cylinder" size="0.050 0.012" pos="0 0 0.012"/>
      <body name="link1" pos="0 0 0.030">
        <joint name="joint1" class="xm540" axis="0 0 1" range="-2.8 2.8"/>
        <!-- The base yaw servo's horn and the shoulder's XM540 in its bracket. -->
        <inertial pos="0 0 0.045" mass="0.30" diaginertia="0.0004 0.0004 0.0003"/>
        <geom class="visual_servo" type="cylinder" size="0.030 0.020" pos="0 0 0.020"/>
        <geom class="visual_servo" type="box" size="0.017 0.025 0.024" pos="0 0 0.066"/>
        <geom class="collision" type="box" size="0.030 0.030 0.045" pos="0 0 0.045"/>
        <body name="link2" pos="0 0 0.072">
          <joint name="joint2" class="xm540" range="-1.9 1.9"/>
          <!-- Upper arm: two frames and the elbow's XM540 at its top. -->
          <inertial pos="0.010 0 0.120" mass="0.32" diaginertia="0.0014 0.0014 0.0002"/>
          <geom class="visual" type="capsule" fromto="0 0 0 0.030 0 0.200" size="0.018"/>
          <geom class="visual_servo" type="box" size="0.017 0.025 0.024" pos="0.030 0 0.200"/>
          <geom class="collision" type="capsule" fromto="0 0 0 0.030 0 0.200" size="0.022"/>
          <body name="link3" pos="0.030 0 0.200">
            <joint name="joint3" class="xm540" range="-1.2 2.6"/>
            <!-- Lower forearm: the forearm roll's XM430. -->
            <inertial pos="0 0 0.050" mass="0.16" diaginertia="0.0002 0.0002 0.00005"/>
            <geom class="visual" type="capsule" fromto="0 0 0 0 0 0.090" size="0.016"/>
            <geom class="collision" type="capsule" fromto="0 0 0 0 0 0.090" size="0.020"/>
            <body name="link4" pos="0 0 0.090">
              <joint name="joint4" class="xm430_roll" range="-2.8 2.8"/>
              <!-- Upper forearm: the wrist pitch's XM430. -->
              <inertial pos="0 0 0.070" mass="0.15" diaginertia="0.0002 0.0002 0.00004"/>
              <geom class="visual" type="capsule" fromto="0 0 0 0 0 0.110" size="0.015"/>
              <geom class="visual_servo" type="box" size="0.014 0.018 0.017" pos="0 0 0.095"/>
              <geom class="collision" type="capsule" fromto="0 0 0 0 0 0.110" size="0.019"/>
              <body name="link5" pos="0 0 0.110">
                <joint name="joint5" class="xm430" range="-2.2 2.2"/>
                <!-- Wrist: the wrist roll's XM430. -->
                <inertial pos="0 0 0.028" mass="0.11" diaginertia="0.00006 0.00006 0.00003"/>
                <geom class="visual_servo" type="box" size="0.014 0.017 0.020" pos="0 0 0.030"/>
                <geom class="collision" type="box" size="0.016 0.020 0.025" pos="0 0 0.025"/>
                <body name="link6" pos="0 0 0.050">
                  <joint name="joint6" class="xm430_roll" range="-3.1416 3.1416"/>
                  <!-- Gripper: its XM430, the rack housing and the palm the fingers slide in. -->
                  <inertial pos="0 0 0.030" mass="0.17" diaginertia="0.00012 0.00010 0.00008"/>
                  <geom class="visual_servo" type="box" size="0.014 0.020 0.017" pos="0 0 0.017"/>
                  <geom name="palm" class="visual" type="box" size="0.012 0.048 0.006" pos="0 0 0.040"/>
                  <geom class="collision" type="box" size="0.016 0.048 0.023" pos="0 0 0.023"/>
                  <site name="tcp" pos="0 0 0.080"/>
                  <camera name="gripper_cam" pos="-0.045 0 0.030" xyaxes="0 -1 0 -1 0 0" fovy="80"/>
                  <body name="finger_l" pos="0 0 0.080">
                    <joint name="gripper" class="finger" axis="0 1 0"/>
                    <inertial pos="0 0.006 -0.010" mass="0.015" diaginertia="0.000004 0.000004 0.000002"/>
                    <geom class="visual" type="box" size="0.009 0.003 0.014" pos="0 0.006 -0.030"/>
                    <geom name="pad_l" class="pad" pos="0 0.003 0"/>
                  </body>
                  <body name="finger_r" pos="0 0 0.080">
                    <joint name="finger_r" class="finger_mirror"/>
                    <inertial pos="0 -0.006 -0.010" mass="0.015" diaginertia="0.000004 0.000004 0.000002"/>
                    <geom class="visual" type="box" size="0.009 0.003 0.014" pos="0 -0.006 -0.030"/>
                    <geom name="pad_r" class="pad" pos="0 -0.003 0"/>
                  </body>
                </body>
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

  <!-- Where both arms of a pair start: the TCP 0.18 m ahead of and 0.17 m above the base, the fingers pointing
       down (14 degrees forward) and open; the two arms' grippers are then 0.24 m apart in the bimanual world
       (qpos: joint1..joint6, gripper, finger_r). -->
  <keyframe>
    <key name="home" qpos="0 -0.4 2.0 0 1.3 0 0.0315 0.0315"/>
  </keyframe>

  <actuator>
    <motor name="joint1" joint="joint1" class="xm540"/>
    <motor name="joint2" joint="joint2" class="xm540"/>
    <motor name="joint3" joint="joint3" class="xm540"/>
    <motor name="joint4" joint="joint4" class="xm430"/>
    <motor name="joint5" joint="joint5" class="xm430"/>
    <motor name="joint6" joint="joint6" class="xm430"/>
    <motor name="gripper" joint="gripper" class="finger"/>
  </actuator>
</mujoco>
