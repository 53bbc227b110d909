<!--
  crrl_mj passenger car (menagerie-style: this file holds the model only; scene.xml adds
  floor, light and the home keyframe).

  Dimensions ~4.5 x 1.9 x 1.5 m, 1,500 kg (1,400 kg sprung + 4 x 25 kg wheels), wheelbase
  2.7 m, track 1.6 m, wheel radius 0.34 m. Rear-wheel drive; brakes on all four wheels;
  Ackermann front steering (the two knuckle targets are computed by crrl_mj.envs.vehicle,
  MuJoCo only tracks them with position servos). Suspension: one sprung slide joint per
  corner (cheap: 4 dofs).

  Geom naming: "<semantic class>-<part>", e.g. "vehicle-chassis"; see crrl_mj/semantics.py.
  Classes: visual geoms are group 2 and never collide; collision geoms are group 3.
  Drive torque and brake commands are set per control step by crrl_mj.envs.vehicle; the
  drive / brake actuators have zero gear: crrl_mj.envs.tyres reads them and applies the tyre
  forces (Magic Formula, friction ellipse, brake hold, drag) at the contact patches every
  substep. The wheel contacts are frictionless and carry the normal load only.
-->
<mujoco model="crrl_car">
  <compiler angle="radian" autolimits="true"/>
  <default>
    <default class="car">
      <geom contype="1" conaffinity="1" friction="1.0 0.01 0.001" solref="0.02 1"/>
      <default class="visual">
        <geom group="2" contype="0" conaffinity="0" density="0" rgba="0.15 0.25 0.6 1"/>
      </default>
      <default class="collision">
        <geom group="3" rgba="0.8 0.3 0.3 0.4"/>
      </default>
      <default class="suspension">
        <joint type="slide" axis="0 0 1" stiffness="60000" damping="4000" range="-0.12 0.12"
               limited="true" armature="1"/>
      </default>
      <default class="steer">
        <joint type="hinge" axis="0 0 1" range="-0.75 0.75" limited="true" damping="20" armature="2"/>
        <position kp="4000" kv="120" ctrlrange="-0.75 0.75" forcerange="-2500 2500"/>
      </default>
      <default class="wheel">
        <joint type="hinge" axis="0 1 0" damping="0.5" armature="0.1"/>
        <!-- frictionless: the contact carries the normal load only, crrl_mj.envs.tyres adds
             the tyre forces at the contact patch. solref / solimp: a softer contact than the
             default (3-4 mm deflection at the static load, 1 cm impedance ramp), so that the
             load changes of hard braking never lift a tyre off the road -->
        <geom type="sphere" size="0.34" mass="25" group="3" friction="0 0 0"
              condim="1" priority="1" solref="0.04 1" solimp="0.9 0.95 0.01" rgba="0.1 0.1 0.1 0.5"/>
        <!-- torque command read by crrl_mj.envs.tyres (gear 0: wheel spin is not simulated) -->
        <motor ctrlrange="-650 650" gear="0"/>
      </default>
      <default class="wheel_visual">
        <geom type="cylinder" size="0.34 0.11" euler="1.5707963 0 0" group="2" contype="0"
              conaffinity="0" density="0" rgba="0.05 0.05 0.05 1"/>
      </default>
      <default class="brake">
        <!-- brake command in [0, 1]; act = the command through the brake's 50 ms hydraulic lag,
             read by crrl_mj.envs.tyres (gear 0: no joint force of its own) -->
        <general dyntype="filterexact" dynprm="0.05" gainprm="0" gear="0" ctrlrange="0 1"/>
      </default>
      <default class="hold">
        <!-- brake pre-sliding displacement (m), the tyre model's only state: act = integral of ctrl -->
        <general dyntype="integrator" gainprm="0" gear="0"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="chassis" childclass="car" pos="0 0 0.6">
      <freejoint name="root"/>
      <!-- low centre of mass for roll stability; box inertia of the sprung mass -->
      <inertial pos="0 0 -0.05" mass="1400" diaginertia="520 2450 2700"/>
      <geom name="vehicle-chassis_collision" class="collision" type="box" size="2.25 0.95 0.35"
            pos="0 0 0.05"/>
      <geom name="vehicle-cabin_collision" class="collision" type="box" size="1.2 0.85 0.28"
            pos="-0.25 0 0.68"/>
      <geom name="vehicle-body" class="visual" type="box" size="2.25 0.95 0.35" pos="0 0 0.05"/>
      <geom name="vehicle-cabin" class="visual" type="box" size="1.2 0.85 0.28" pos="-0.25 0 0.68"
            rgba="0.2 0.3 0.7 1"/>
      <site name="imu" pos="0 0 0"/>
      <camera name="segmentation" pos="2.0 0 1.0" xyaxes="0 -1 0 0.139 0 0.990" fovy="87.7"/>
      <camera name="track" mode="track" pos="-9 0 3.5" xyaxes="0 -1 0 0.36 0 0.93" fovy="60"/>

      <body name="fl_knuckle" pos="1.35 0.8 -0.26">
        <joint name="fl_suspension" class="suspension"/>
        <joint name="fl_steer" class="steer"/>
        <inertial pos="0 0 0" mass="5" diaginertia="0.05 0.05 0.05"/>
        <site name="fl_hub" pos="0 0 0" size="0.02" group="4"/>
        <body name="fl_wheel">
          <joint name="fl_roll" class="wheel"/>
          <geom name="vehicle-fl_tyre" class="wheel"/>
          <geom name="vehicle-fl_rim" class="wheel_visual"/>
        </body>
      </body>
      <body name="fr_knuckle" pos="1.35 -0.8 -0.26">
        <joint name="fr_suspension" class="suspension"/>
        <joint name="fr_steer" class="steer"/>
        <inertial pos="0 0 0" mass="5" diaginertia="0.05 0.05 0.05"/>
        <site name="fr_hub" pos="0 0 0" size="0.02" group="4"/>
        <body name="fr_wheel">
          <joint name="fr_roll" class="wheel"/>
          <geom name="vehicle-fr_tyre" class="wheel"/>
          <geom name="vehicle-fr_rim" class="wheel_visual"/>
        </body>
      </body>
      <body name="rl_carrier" pos="-1.35 0.8 -0.26">
        <joint name="rl_suspension" class="suspension"/>
        <inertial pos="0 0 0" mass="5" diaginertia="0.05 0.05 0.05"/>
        <site name="rl_hub" pos="0 0 0" size="0.02" group="4"/>
        <body name="rl_wheel">
          <joint name="rl_roll" class="wheel"/>
          <geom name="vehicle-rl_tyre" class="wheel"/>
          <geom name="vehicle-rl_rim" class="wheel_visual"/>
        </body>
      </body>
      <body name="rr_carrier" pos="-1.35 -0.8 -0.26">
        <joint name="rr_suspension" class="suspension"/>
        <inertial pos="0 0 0" mass="5" diaginertia="0.05 0.05 0.05"/>
        <site name="rr_hub" pos="0 0 0" size="0.02" group="4"/>
        <body name="rr_wheel">
          <joint name="rr_roll" class="wheel"/>
          <geom name="vehicle-rr_tyre" class="wheel"/>
          <geom name="vehicle-rr_rim" class="wheel_visual"/>
        </body>
      </body>
    </body>
  </worldbody>

  <contact>
    <!-- wheels sit inside the body's wheel arches: never collide with their own chassis -->
    <exclude name="fl_arch" body1="chassis" body2="fl_wheel"/>
    <exclude name="fr_arch" body1="chassis" body2="fr_wheel"/>
    <exclude name="rl_arch" body1="chassis" body2="rl_wheel"/>
    <exclude name="rr_arch" body1="chassis" body2="rr_wheel"/>
  </contact>

  <actuator>
    <position name="fl_steer" class="steer" joint="fl_steer"/>
    <position name="fr_steer" class="steer" joint="fr_steer"/>
    <motor name="rl_drive" class="wheel" joint="rl_roll"/>
    <motor name="rr_drive" class="wheel" joint="rr_roll"/>
    <general name="fl_brake" class="brake" joint="fl_roll"/>
    <general name="fr_brake" class="brake" joint="fr_roll"/>
    <general name="rl_brake" class="brake" joint="rl_roll"/>
    <general name="rr_brake" class="brake" joint="rr_roll"/>
    <general name="fl_hold" class="hold" joint="fl_roll"/>
    <general name="fr_hold" class="hold" joint="fr_roll"/>
    <general name="rl_hold" class="hold" joint="rl_roll"/>
    <general name="rr_hold" class="hold" joint="rr_roll"/>
  </actuator>

  <sensor>
    <velocimeter name="velocity" site="imu"/>
    <framequat name="orientation" objtype="site" objname="imu"/>
    <!-- read by crrl_mj.envs.tyres every substep (one gather): hub velocity in the steered
         knuckle frame (forward, left, up), suspension deflection and rate, tyre contacts
         found (position stage: known after mj_step1) -->
    <velocimeter name="fl_hub_velocity" site="fl_hub"/>
    <velocimeter name="fr_hub_velocity" site="fr_hub"/>
    <velocimeter name="rl_hub_velocity" site="rl_hub"/>
    <velocimeter name="rr_hub_velocity" site="rr_hub"/>
    <jointpos name="fl_suspension_pos" joint="fl_suspension"/>
    <jointpos name="fr_suspension_pos" joint="fr_suspension"/>
    <jointpos name="rl_suspension_pos" joint="rl_suspension"/>
    <jointpos name="rr_suspension_pos" joint="rr_suspension"/>
    <jointvel name="fl_suspension_vel" joint="fl_suspension"/>
    <jointvel name="fr_suspension_vel" joint="fr_suspension"/>
    <jointvel name="rl_suspension_vel" joint="rl_suspension"/>
    <jointvel name="rr_suspension_vel" joint="rr_suspension"/>
    <contact name="fl_tyre_contact" geom1="vehicle-fl_tyre" data="found"/>
    <contact name="fr_tyre_contact" geom1="vehicle-fr_tyre" data="found"/>
    <contact name="rl_tyre_contact" geom1="vehicle-rl_tyre" data="found"/>
    <contact name="rr_tyre_contact" geom1="vehicle-rr_tyre" data="found"/>
  </sensor>
</mujoco>
