<!--
  Two-axis gun turret (azimuth and elevation) on a tracked hull that yaws, heaves, pitches and rolls.

  world -> hull_base (hinge hull_yaw, z: the steering, torque-driven like turret_azimuth's hull)
        -> hull      (slide hull_bounce z, hinges hull_pitch y and hull_roll x, all at the hull's
                      centre of mass, which is the pitch/roll centre)
        -> turret    (hinge azimuth, the turret's z: traverse, azimuth_motor)
        -> gun       (hinge elevation about -y at the trunnion, so a positive angle raises the muzzle:
                      elevation_motor)

  Masses and inertias: a 55 t tracked vehicle (main battle tank class).
  - hull 39,000 kg, a 7.5 x 3.5 x 1.2 m box: I = m/12 (b^2 + c^2) gives Ixx 44,490, Iyy 187,500,
    Izz 222,600 kg m^2.
  - turret 14,000 kg, centre of mass 0.5 m above the ring and 0.1429 m behind the azimuth axis, so
    that with the gun (2,000 kg, 1.0 m ahead) the rotating mass is balanced about the axis, as a turret
    bustle is designed to do (else the turret swings like a pendulum whenever the hull rolls):
    Izz 15,000 kg m^2 about its centre of mass (0.5 m r^2 of a 1.46 m radius disc), Ixx = Iyy 9,700.
  - gun 2,000 kg (barrel, breech, cradle), balanced about the trunnion unless a scenario sets
    [gun] unbalance: Iyy = Izz 3,400 kg m^2 about the trunnion (the public figure for a main gun's
    elevation inertia), Ixx 80 kg m^2 about the bore.
  - About the azimuth axis the turret and gun give 15,000 + 14,000 x 0.1429^2 + 3,400 + 2,000 x 1.0^2
    = 20,686 kg m^2 (a public MBT stabilizer model quotes up to 24,480); the loop reads both axes'
    inertias from the joint-space mass matrix at the initial pose.
  - hull_base 2,000 kg: the frame the hull yaws with (it carries no suspension mass).

  The suspension is not in this file: turret_stab adds one fixed tendon per road-wheel station,
  length = bounce - x_j pitch + y_j roll (the station's vertical deflection, small angles), with the
  spring and damper of the scenario's [vehicle] table, and a general actuator per station through
  which the road acts (see turret_stab/vehicle.py). Without them (a "prescribed" hull) the motors
  bounce_drive, pitch_drive and roll_drive move the hull.

  Geoms are visual only (no contacts).
-->
<mujoco model="turret_two_axis">
  <compiler angle="radian" autolimits="true"/>

  <option timestep="1e-4" integrator="implicitfast" gravity="0 0 -9.81">
    <flag contact="disable"/>
  </option>

  <default>
    <default class="turret_two_axis">
      <geom contype="0" conaffinity="0" group="2"/>
      <joint damping="0" armature="0" frictionloss="0"/>
      <motor gear="1"/>
      <site size="0.05" group="4"/>
    </default>
  </default>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.25 0.27 0.28" rgb2="0.2 0.22 0.23"
      width="512" height="512"/>
    <material name="ground" texture="grid" texrepeat="16 16" reflectance="0.1"/>
    <material name="hull" rgba="0.33 0.38 0.25 1"/>
    <material name="turret" rgba="0.42 0.47 0.32 1"/>
    <material name="barrel" rgba="0.2 0.2 0.2 1"/>
    <material name="track" rgba="0.12 0.12 0.12 1"/>
    <material name="wheel" rgba="0.18 0.18 0.18 1"/>
  </asset>

  <worldbody>
    <light name="sun" pos="0 0 20" dir="0 0 -1" directional="true"/>
    <geom name="ground" type="plane" size="60 60 0.1" material="ground" contype="0" conaffinity="0"/>

    <body name="hull_base" childclass="turret_two_axis">
      <inertial pos="0 0 0" mass="2000" diaginertia="2000 2000 2000"/>
      <joint name="hull_yaw" type="hinge" axis="0 0 1"/>

      <body name="hull" pos="0 0 1.1">
        <inertial pos="0 0 0" mass="39000" diaginertia="44490 187500 222600"/>
        <joint name="hull_bounce" type="slide" axis="0 0 1"/>
        <joint name="hull_pitch" type="hinge" axis="0 1 0"/>
        <joint name="hull_roll" type="hinge" axis="1 0 0"/>
        <geom name="hull_body" type="box" size="3.75 1.75 0.6" material="hull"/>
        <geom name="track_left" type="box" pos="0 1.45 -0.55" size="3.6 0.3 0.45" material="track"/>
        <geom name="track_right" type="box" pos="0 -1.45 -0.55" size="3.6 0.3 0.45" material="track"/>
        <geom name="wheel_l1" type="cylinder" pos="2.25 1.45 -0.8" zaxis="0 1 0" size="0.33 0.32" material="wheel"/>
        <geom name="wheel_l2" type="cylinder" pos="1.35 1.45 -0.8" zaxis="0 1 0" size="0.33 0.32" material="wheel"/>
        <geom name="wheel_l3" type="cylinder" pos="0.45 1.45 -0.8" zaxis="0 1 0" size="0.33 0.32" material="wheel"/>
        <geom name="wheel_l4" type="cylinder" pos="-0.45 1.45 -0.8" zaxis="0 1 0" size="0.33 0.32" material="wheel"/>
        <geom name="wheel_l5" type="cylinder" pos="-1.35 1.45 -0.8" zaxis="0 1 0" size="0.33 0.32" material="wheel"/>
        <geom name="wheel_l6" type="cylinder" pos="-2.25 1.45 -0.8" zaxis="0 1 0" size="0.33 0.32" material="wheel"/>
        <geom name="wheel_r1" type="cylinder" pos="2.25 -1.45 -0.8" zaxis="0 1 0" size="0.33 0.32" material="wheel"/>
        <geom name="wheel_r2" type="cylinder" pos="1.35 -1.45 -0.8" zaxis="0 1 0" size="0.33 0.32" material="wheel"/>
        <geom name="wheel_r3" type="cylinder" pos="0.45 -1.45 -0.8" zaxis="0 1 0" size="0.33 0.32" material="wheel"/>
        <geom name="wheel_r4" type="cylinder" pos="-0.45 -1.45 -0.8" zaxis="0 1 0" size="0.33 0.32" material="wheel"/>
        <geom name="wheel_r5" type="cylinder" pos="-1.35 -1.45 -0.8" zaxis="0 1 0" size="0.33 0.32" material="wheel"/>
        <geom name="wheel_r6" type="cylinder" pos="-2.25 -1.45 -0.8" zaxis="0 1 0" size="0.33 0.32" material="wheel"/>
        <site name="hull_imu" pos="0 0 0"/>

        <body name="turret" pos="0 0 0.6">
          <inertial pos="-0.142857 0 0.5" mass="14000" diaginertia="9700 9700 15000"/>
          <joint name="azimuth" type="hinge" axis="0 0 1"/>
          <geom name="turret_ring" type="cylinder" pos="0 0 0.05" size="1.2 0.05" material="turret"/>
          <geom name="turret_body" type="box" pos="-0.2 0 0.5" size="1.6 1.3 0.45" material="turret"/>
          <site name="turret_imu" pos="0 0 0.5"/>
          <site name="trunnion" pos="1.0 0 0.55"/>

          <body name="gun" pos="1.0 0 0.55">
            <inertial pos="0 0 0" mass="2000" diaginertia="80 3400 3400"/>
            <joint name="elevation" type="hinge" axis="0 -1 0" range="-0.17 0.35" limited="false"/>
            <geom name="mantlet" type="box" pos="0.25 0 0" size="0.25 0.45 0.3" material="turret"/>
            <geom name="breech" type="box" pos="-0.6 0 0" size="0.6 0.25 0.22" material="barrel"/>
            <geom name="barrel" type="cylinder" fromto="0.3 0 0 5.6 0 0" size="0.08" material="barrel"/>
            <site name="gun_imu" pos="0 0 0"/>
            <site name="trunnion_accelerometer" pos="0 0 0"/>
            <site name="muzzle" pos="5.6 0 0"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <!-- Torque motors; turret_stab computes the hull drives' torques (steering yaw always; bounce,
         pitch and roll only for a prescribed hull). -->
    <motor name="hull_drive" joint="hull_yaw" class="turret_two_axis"/>
    <motor name="bounce_drive" joint="hull_bounce" class="turret_two_axis"/>
    <motor name="pitch_drive" joint="hull_pitch" class="turret_two_axis"/>
    <motor name="roll_drive" joint="hull_roll" class="turret_two_axis"/>
    <!-- The stabilizer's motors, u in N m; a scenario's torque_limit clamps them. -->
    <motor name="azimuth_motor" joint="azimuth" class="turret_two_axis"/>
    <motor name="elevation_motor" joint="elevation" class="turret_two_axis"/>
  </actuator>

  <sensor>
    <gyro name="hull_gyro" site="hull_imu" noise="0"/>
    <gyro name="turret_gyro" site="turret_imu" noise="0"/>
    <gyro name="gun_gyro" site="gun_imu" noise="0"/>
    <jointvel name="azimuth_rate" joint="azimuth" noise="0"/>
    <jointvel name="elevation_rate" joint="elevation" noise="0"/>
    <jointpos name="azimuth_angle" joint="azimuth"/>
    <jointpos name="elevation_angle" joint="elevation"/>
    <accelerometer name="trunnion_accel" site="trunnion_accelerometer"/>
  </sensor>
</mujoco>
