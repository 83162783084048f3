<!-- Put-Three-Balls-in-Drawer: what does not depend on the scene's parameters. bihil.sim.balls adds the
cabinet, the three drawers and the three balls (sized by task.scene), places the table's colour and the top
camera's height, and attaches the leader/follower pair (assets/omx.xml). World frame: the follower's base at
the origin, the table top at z = 0, the cabinet in front (+x). -->
<mujoco model="balls">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" integrator="implicitfast" cone="elliptic" impratio="10" jacobian="dense"/>
  <visual>
    <!-- Coarse tessellation, no shadows or multisampling: a 96x128 frame stays well under a millisecond on
         a software GL (bench/record.py). offwidth is set to fit every camera side by side. -->
    <quality shadowsize="0" offsamples="0" numslices="8" numstacks="4" numquads="1"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5"/>
  </visual>
  <default>
    <geom solref="0.004 1" solimp="0.95 0.99 0.001"/>
  </default>
  <worldbody>
    <light pos="0.1 0 1.2" dir="0 0 -1" diffuse="0.4 0.4 0.4" castshadow="false"/>
    <!-- its contact bits and colour: bihil.sim.balls -->
    <geom name="table" type="box" size="0.45 0.45 0.01" pos="0.1 0 -0.01"/>
    <camera name="top" xyaxes="0 -1 0 1 0 0" fovy="55"/>
  </worldbody>
</mujoco>
