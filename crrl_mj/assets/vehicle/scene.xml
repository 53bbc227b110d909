<!-- Stand-alone scene for the car: flat floor, light and the home keyframe. -->
<mujoco model="crrl_car_scene">
  <include file="vehicle.xml"/>
  <option timestep="0.005" integrator="implicitfast"/>
  <visual>
    <quality shadowsize="0" offsamples="0" numslices="12" numstacks="6"/>
    <global offwidth="640" offheight="480"/>
  </visual>
  <worldbody>
    <light name="sun" pos="0 0 50" dir="0 0 -1" directional="true"/>
    <geom name="road-floor" type="plane" size="0 0 0.05" rgba="0.5 0.25 0.5 1"/>
  </worldbody>
  <keyframe>
    <!-- chassis resting on its springs (5.7 cm sag), wheels straight -->
    <key name="home" qpos="0 0 0.538 1 0 0 0  0.0572 0 0  0.0572 0 0  0.0572 0  0.0572 0"/>
  </keyframe>
</mujoco>
