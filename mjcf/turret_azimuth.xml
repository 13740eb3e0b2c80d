<!--
  Turret on a vehicle hull, azimuth (traverse) axis only.

  world -> hull (hinge hull_yaw, torque-driven by a rate servo in the control callback: the
                disturbance v_d)
        -> turret (coaxial hinge turret_yaw, traverse motor: the control torque u)

  The turret's inertia about the azimuth axis is exactly 1 kg m^2, so the paper's plant,
  Eq. (1) dv/dt = u - Fr(v_r), holds in SI units (u in N m, v in rad/s).
  Bearing friction Fr(v_r) is NOT modelled here: turret_stab applies it in mjcb_passive
  from the relative rate v_r = qvel[turret_yaw]. The turret hinge has no damping,
  armature or frictionloss, so without the callback the bearing is ideal.

  Geoms are visual only (no contacts); inertias are given explicitly.
-->
<mujoco model="turret_azimuth">
  <compiler angle="radian" autolimits="true"/>

  <option timestep="1e-4" integrator="implicitfast">
    <flag contact="disable"/>
  </option>

  <default>
    <default class="turret_azimuth">
      <geom contype="0" conaffinity="0" group="2"/>
      <joint axis="0 0 1" damping="0" armature="0" frictionloss="0"/>
    </default>
  </default>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.25 0.27 0.28" rgb2="0.2 0.22 0.23"
      width="512" height="512"/>
    <material name="ground" texture="grid" texrepeat="8 8" reflectance="0.1"/>
    <material name="hull" rgba="0.33 0.38 0.25 1"/>
    <material name="turret" rgba="0.42 0.47 0.32 1"/>
    <material name="barrel" rgba="0.2 0.2 0.2 1"/>
    <material name="track" rgba="0.12 0.12 0.12 1"/>
  </asset>

  <worldbody>
    <light name="sun" pos="0 0 12" dir="0 0 -1" directional="true"/>
    <geom name="ground" type="plane" size="20 20 0.1" material="ground" contype="0" conaffinity="0"/>

    <body name="hull" pos="0 0 0.9" childclass="turret_azimuth">
      <!-- Hull yaw inertia of a light armoured vehicle; the drive stiffness below is sized to it. -->
      <inertial pos="0 0 0" mass="20000" diaginertia="30000 90000 100000"/>
      <joint name="hull_yaw" type="hinge"/>
      <geom name="hull_body" type="box" size="3.2 1.6 0.45" material="hull"/>
      <geom name="track_left" type="box" pos="0 1.75 -0.35" size="3.4 0.3 0.45" material="track"/>
      <geom name="track_right" type="box" pos="0 -1.75 -0.35" size="3.4 0.3 0.45" material="track"/>
      <site name="hull_imu" pos="0 0 0.45" size="0.05"/>

      <body name="turret" pos="0 0 0.45">
        <!-- Izz = 1 kg m^2 exactly: the paper's unit inertia. Centre of mass on the axis. -->
        <inertial pos="0 0 0.3" mass="10" diaginertia="0.8 0.8 1"/>
        <joint name="turret_yaw" type="hinge"/>
        <geom name="turret_ring" type="cylinder" pos="0 0 0.05" size="1.1 0.05" material="turret"/>
        <geom name="turret_body" type="box" pos="0 0 0.35" size="1.2 1.0 0.3" material="turret"/>
        <geom name="mantlet" type="box" pos="1.3 0 0.35" size="0.15 0.35 0.2" material="turret"/>
        <geom name="barrel" type="cylinder" fromto="1.4 0 0.35 5.4 0 0.35" size="0.07" material="barrel"/>
        <site name="turret_imu" pos="0 0 0.35" size="0.05"/>
      </body>
    </body>
  </worldbody>

  <actuator>
    <!-- Hull drive: a torque motor. turret_stab computes its torque each step as the deadbeat
         rate servo tau = I_hull (v_d(t + h) - v_hull) / h (I_hull = 1 / (M^-1)[hull_yaw, hull_yaw]),
         so the hull reaches v_d(t + h) at the end of every step while the turret's reaction
         still moves it. The servo is explicit on purpose: MuJoCo's constraint solver works from
         the explicit acceleration, and an implicitly integrated stiff velocity actuator (kv = 1e10
         was used before) shows it 1 + h kv / I_hull = 11 times the hull's real acceleration,
         which gave MuJoCo's own joint friction (frictionloss) the wrong sign in up to 37% of steps
         of a sliding bearing. With a motor the solver sees the real acceleration. -->
    <motor name="hull_drive" joint="hull_yaw" gear="1"/>
    <!-- Traverse motor between hull and turret: u in N m, no torque limit by default. -->
    <motor name="traverse_motor" joint="turret_yaw" gear="1"/>
  </actuator>

  <sensor>
    <gyro name="turret_gyro" site="turret_imu" noise="0"/>
    <gyro name="hull_gyro" site="hull_imu" noise="0"/>
    <jointvel name="traverse_rate" joint="turret_yaw" noise="0"/>
  </sensor>
</mujoco>
