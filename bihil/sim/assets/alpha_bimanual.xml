<!-- The bimanual base world: what does not depend on the scene's parameters. bihil.sim.bimanual sizes and
places the table and the cameras (BimanualWorld, overridable from task.scene), attaches the four ALPHA-alpha
arms (assets/alpha.xml: left/right followers on the table, their leaders off-scene), and the task modules
(bihil.sim.cups, bihil.sim.pegs) add their objects. World frame: origin at the table centre, table top at
z = 0; the operator's side is -x, so the left arm stands at +y. -->
<mujoco model="alpha_bimanual">
  <compiler angle="radian" autolimits="true"/>
  <!-- dense Jacobian: the tests read the contacts' joint torque from efc_J (bihil.sim.episode). -->
  <option timestep="0.001" integrator="implicitfast" cone="elliptic" impratio="10" jacobian="dense"/>
  <visual>
    <!-- As the balls scene: coarse tessellation, no shadows or multisampling (software GL on CPU machines).
         offwidth is set to fit every camera side by side. -->
    <quality shadowsize="0" offsamples="0" numslices="8" numstacks="4" numquads="1"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5"/>
  </visual>
  <default>
    <!-- Objects added by the task modules; the arms carry their own collision class. -->
    <geom solref="0.004 1" solimp="0.95 0.99 0.001"/>
  </default>
  <worldbody>
    <light name="overhead" pos="0 0 1.4" dir="0 0 -1" diffuse="0.45 0.45 0.45" castshadow="false"/>
    <!-- size, position, colour and contact bits: bihil.sim.bimanual -->
    <geom name="table" type="box" size="0.4 0.55 0.01" pos="0 0 -0.01"/>
    <!-- Looking down, image up = +x (away from the operator), image right = -y: the left arm on the left. -->
    <camera name="top" xyaxes="0 -1 0 1 0 0" fovy="60"/>
    <!-- Orientation from its position and target: bihil.sim.bimanual. -->
    <camera name="side" fovy="55"/>
  </worldbody>
</mujoco>
