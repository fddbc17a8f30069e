<!--
  wip7: the paper's scaled-down 7-DOF planar wheeled inverted pendulum humanoid (section IV,
  Fig. 2b / 3b), kept in the sagittal x-z plane. Minimal coordinates [x, q1..q6]:
    x   forward wheel travel (R * absolute wheel angle, no slip)
    q1  base-link pitch w.r.t. the vertical        = root_pitch
    q2..q6 relative pitch joints                   = j2 (waist) .. j6 (wrist)
  Positive pitch (about +y) leans forward (+x). At qpos = 0 every link points straight up.
  Masses and lengths are taken from Golem Krang's URDF (see README.md); inertias are the
  uniform-box (base, links, tray) or solid-cylinder (wheel) inertia of each body's geom with its
  mass. inertiafromgeom="false": the <inertial> elements are the single source of truth for both
  MuJoCo and Pinocchio (pinocchio.buildModelFromMJCF loads this same file).
-->
<mujoco model="wip7">
  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>
  <!-- Elliptic friction cones with impratio 10 make the wheel contact stiff in the tangential
       direction: measured slip 0.06 % (pyramidal, impratio 1: 0.39 %), see README. -->
  <option timestep="0.001" integrator="implicitfast" gravity="0 0 -9.81" cone="elliptic"
          impratio="10"/>

  <default>
    <!-- Robot geoms collide with the floor only: contype 0 / conaffinity 1 against the floor's
         contype 1 / conaffinity 0, so robot-robot pairs never collide and any non-wheel
         contact with the floor is a detectable fall. -->
    <geom contype="0" conaffinity="1" condim="3" friction="1.0 0.005 0.0001"/>
    <joint damping="0.5" armature="0"/>
    <motor ctrllimited="true"/>
  </default>

  <visual>
    <global offwidth="1280" offheight="960"/>
  </visual>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.82 0.82 0.82" rgb2="0.68 0.68 0.68"
             width="512" height="512"/>
    <material name="grid" texture="grid" texrepeat="4 4" texuniform="true"/>
  </asset>

  <worldbody>
    <light name="sun" pos="0 -3 4" dir="0 0.6 -0.8" directional="true"/>
    <geom name="floor" type="plane" size="0 0 0.05" material="grid" contype="1" conaffinity="0"/>

    <body name="base" pos="0 0 0.25">
      <!-- Planar root (docs/architecture.md): slide x, slide z, hinge pitch; unactuated, no
           damping. The base origin is the wheel axle. -->
      <joint name="root_x" type="slide" axis="1 0 0" damping="0"/>
      <joint name="root_z" type="slide" axis="0 0 1" damping="0"/>
      <joint name="root_pitch" type="hinge" axis="0 1 0" damping="0"/>
      <!-- Krang's base (81.9 kg, batteries + wheel motors), lightened to 78 kg; CoM 0.20 m
           above the axle (box spans z -0.10 .. 0.50). -->
      <inertial pos="0 0 0.2" mass="78.0" diaginertia="3.965 3.04785 2.33285"/>
      <geom name="base_box" type="box" size="0.165 0.25 0.30" pos="0 0 0.2" rgba="0.25 0.3 0.4 1"/>

      <!-- Krang's two 4.66 kg wheels merged into one planar wheel: a 9.32 kg drum as wide as
           the base (0.6 m; Krang's track is 0.715 m), solid-cylinder inertia (about the axle
           m R^2 / 2). Hinge about +y: positive rotation rolls to +x. -->
      <body name="wheel" pos="0 0 0">
        <joint name="wheel" type="hinge" axis="0 1 0"/>
        <inertial pos="0 0 0" mass="9.32" diaginertia="0.425233 0.29125 0.425233"/>
        <geom name="wheel" type="cylinder" size="0.25 0.3" quat="0.70710678 0.70710678 0 0"
              friction="1.5 0.005 0.0001" rgba="0.1 0.1 0.1 1"/>
        <geom name="wheel_mark" type="box" size="0.2 0.301 0.015" contype="0" conaffinity="0"
              rgba="0.9 0.9 0.9 1"/>
      </body>

      <!-- Spine: Krang's Spine link (10.3 kg, waist-to-torso 0.584 m), waist on top of the base. -->
      <body name="spine" pos="0 0 0.5">
        <joint name="j2" type="hinge" axis="0 1 0" range="-0.5 2.7"/>
        <inertial pos="0 0 0.292" mass="10.3" diaginertia="0.34218 0.3051 0.0618"/>
        <geom name="spine" type="box" size="0.06 0.12 0.292" pos="0 0 0.292" rgba="0.45 0.5 0.6 1"/>

        <!-- Torso: Krang's Bracket + Kinect (10.17 + 0.705 kg); shoulder 0.2 m above j3. -->
        <body name="torso" pos="0 0 0.584">
          <joint name="j3" type="hinge" axis="0 1 0" range="-0.8 0.8"/>
          <inertial pos="0 0 0.125" mass="10.9" diaginertia="0.138521 0.0931042 0.118083"/>
          <geom name="torso" type="box" size="0.10 0.15 0.125" pos="0 0 0.125"
                rgba="0.6 0.62 0.7 1"/>

          <!-- Both arms merged (planar): upper arm = 2 x (L1 + L2) = 12.44 kg, 0.328 m. -->
          <body name="upper_arm" pos="0 0 0.2">
            <joint name="j4" type="hinge" axis="0 1 0" range="-3.1416 3.1416"/>
            <inertial pos="0 0 0.164" mass="12.44" diaginertia="0.131847 0.121895 0.0306853"/>
            <geom name="upper_arm" type="box" size="0.05 0.07 0.164" pos="0 0 0.164"
                  rgba="0.8 0.55 0.2 1"/>

            <!-- Forearm = 2 x (L3 + L4) = 7.57 kg, 0.276 m. -->
            <body name="forearm" pos="0 0 0.328">
              <joint name="j5" type="hinge" axis="0 1 0" range="-2.094 2.094"/>
              <inertial pos="0 0 0.138" mass="7.57" diaginertia="0.0571384 0.0531641 0.0141937"/>
              <geom name="forearm" type="box" size="0.045 0.06 0.138" pos="0 0 0.138"
                    rgba="0.85 0.6 0.25 1"/>

              <!-- Hand = 2 x (L5 + L6 + gripper) = 10.28 kg, 0.2 m. -->
              <body name="hand" pos="0 0 0.276">
                <joint name="j6" type="hinge" axis="0 1 0" range="-2.094 2.094"/>
                <inertial pos="0 0 0.1" mass="10.28" diaginertia="0.0466027 0.0397493 0.0178187"/>
                <geom name="hand" type="box" size="0.04 0.06 0.10" pos="0 0 0.1"
                      rgba="0.9 0.7 0.3 1"/>

                <!-- The object (the paper's red line): a 0.5 kg, 0.3 x 0.3 x 0.01 m tray
                     resting on the hand's upper face, welded (no joint). Its frame is the
                     hand frame rotated by -pi/2 about y: the tray is level when the hand
                     points forward, i.e. root_pitch + j2 + ... + j6 = pi/2 (keyframe init). -->
                <body name="tray" pos="-0.045 0 0.18" quat="0.70710678 0 -0.70710678 0">
                  <inertial pos="0 0 0" mass="0.5" diaginertia="0.00375417 0.00375417 0.0075"/>
                  <geom name="tray" type="box" size="0.15 0.15 0.005" rgba="0.85 0.1 0.1 1"/>
                  <site name="tray_center" pos="0 0 0" size="0.01" rgba="1 1 0 1"/>
                </body>
                <!-- The end-effector site sits on the hand at the tray centre with the tray's
                     frame, so it survives the loader removing the tray (scene tray=false). -->
                <site name="ee" pos="-0.045 0 0.18" quat="0.70710678 0 -0.70710678 0" size="0.015"
                      type="box" rgba="0 1 0 0.5"/>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <!-- One motor per actuated joint, named as the joint. The wheel motor acts between base and
         wheel, so its reaction actuates the base pitch q1 (paper eq 4-5). Limits in N.m. -->
    <motor name="wheel" joint="wheel" ctrlrange="-300 300"/>
    <motor name="j2" joint="j2" ctrlrange="-600 600"/>
    <motor name="j3" joint="j3" ctrlrange="-350 350"/>
    <motor name="j4" joint="j4" ctrlrange="-200 200"/>
    <motor name="j5" joint="j5" ctrlrange="-100 100"/>
    <motor name="j6" joint="j6" ctrlrange="-30 30"/>
  </actuator>

  <keyframe>
    <!-- Arms forward holding the tray: j2 = j3 = 0, j4 = 2.6, j5 = -1.2 chosen; root_pitch
         solved so the total CoM is over the axle, j6 so the tray is level (sum = pi/2). -->
    <key name="init" qpos="0 0 -0.1308326355187786 0 0 0 2.6 -1.2 0.301628962313675"/>
  </keyframe>
</mujoco>
