<!--
  A Franka Emika Panda on a table with a cube and a plate: the shipped
  pick-and-place scene of vlaps.

  Built for vlaps from the Panda's published kinematics and identified dynamics
  (Franka Emika's datasheet and the parameters of Gaz et al., "Dynamic
  Identification of the Franka Emika Panda Robot", RA-L 2019, as used by
  MuJoCo Menagerie). Geometry is primitive shapes, not Franka's meshes, so the
  scene carries no third-party assets. License: the project's (MIT OR Apache-2.0).

  Naming follows robosuite's where vlaps relies on it: the control site is
  `grip_site`, the cameras are `agentview` and `robot0_eye_in_hand`.
-->
<mujoco model="vlaps_panda_pick_place">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="10"/>

  <visual>
    <quality shadowsize="0" offsamples="0"/>
    <global offwidth="256" offheight="256"/>
  </visual>

  <default>
    <default class="link">
      <joint damping="0.1" armature="0.1" frictionloss="0"/>
      <geom type="capsule" contype="0" conaffinity="0" group="1" rgba="0.93 0.93 0.93 1" mass="0"/>
    </default>
    <default class="finger">
      <geom type="box" contype="1" conaffinity="1" condim="4" friction="1.5 0.01 0.001"
            solref="0.01 1" solimp="0.95 0.99 0.001" rgba="0.2 0.2 0.2 1" mass="0"/>
    </default>
    <default class="object">
      <geom contype="1" conaffinity="1" condim="4" friction="1 0.005 0.0001"/>
    </default>
  </default>

  <asset>
    <texture name="floor" type="2d" builtin="checker" rgb1="0.35 0.37 0.4" rgb2="0.3 0.32 0.35" width="256" height="256"/>
    <material name="floor" texture="floor" texrepeat="6 6"/>
    <material name="table" rgba="0.55 0.42 0.3 1"/>
  </asset>

  <worldbody>
    <light name="top" pos="0 0 3" dir="0 0 -1" diffuse="0.8 0.8 0.8"/>
    <light name="front" pos="1.5 0 2" dir="-1 0 -1" diffuse="0.4 0.4 0.4"/>
    <geom name="floor" type="plane" size="3 3 0.1" material="floor" contype="1" conaffinity="1"/>
    <geom name="table" type="box" pos="0 0 0.4" size="0.4 0.6 0.4" material="table" contype="1" conaffinity="1"/>
    <geom name="mount" type="box" pos="-0.56 0 0.45" size="0.12 0.12 0.45" rgba="0.15 0.15 0.15 1" contype="1" conaffinity="1"/>
    <site name="table_center" pos="0 0 0.8" size="0.01" rgba="0 0 0 0"/>
    <camera name="agentview" pos="0.95 0 1.45" xyaxes="0 1 0 -0.5 0 0.85" fovy="45"/>

    <body name="link0" pos="-0.56 0 0.9" childclass="link">
      <inertial mass="0.629769" pos="-0.041018 -0.00014 0.049974"
                fullinertia="0.00315 0.00388 0.004285 8.2904e-07 0.00015 8.2299e-06"/>
      <geom fromto="0 0 0.02 0 0 0.14" size="0.065"/>
      <body name="link1" pos="0 0 0.333">
        <inertial mass="4.970684" pos="0.003875 0.002081 -0.04762"
                  fullinertia="0.70337 0.70661 0.0091170 -0.00013900 0.0067720 0.019169"/>
        <joint name="joint1" axis="0 0 1" range="-2.8973 2.8973"/>
        <geom fromto="0 0 -0.19 0 0 -0.02" size="0.06"/>
        <body name="link2" quat="1 -1 0 0">
          <inertial mass="0.646926" pos="-0.003141 -0.02872 0.003495"
                    fullinertia="0.0079620 0.028110 0.025995 -0.003925 0.010254 0.000704"/>
          <joint name="joint2" axis="0 0 1" range="-1.7628 1.7628"/>
          <geom fromto="0 0 -0.06 0 0 0.06" size="0.06"/>
          <geom fromto="0 0 0 0 -0.2 0" size="0.06"/>
          <body name="link3" pos="0 -0.316 0" quat="1 1 0 0">
            <inertial mass="3.228604" pos="0.027518 0.039252 -0.066502"
                      fullinertia="0.037242 0.036155 0.01083 -0.004761 -0.011396 -0.012805"/>
            <joint name="joint3" axis="0 0 1" range="-2.8973 2.8973"/>
            <geom fromto="0 0 -0.12 0 0 0" size="0.055"/>
            <geom fromto="0 0 0 0.0825 0 0" size="0.055"/>
            <body name="link4" pos="0.0825 0 0" quat="1 1 0 0">
              <inertial mass="3.587895" pos="-0.05317 0.104419 0.027454"
                        fullinertia="0.025853 0.019552 0.028323 0.007796 -0.001332 0.008641"/>
              <joint name="joint4" axis="0 0 1" range="-3.0718 -0.0698"/>
              <geom fromto="0 0 -0.06 0 0 0.06" size="0.055"/>
              <geom fromto="0 0 0 -0.0825 0.08 0" size="0.055"/>
              <body name="link5" pos="-0.0825 0.384 0" quat="1 -1 0 0">
                <inertial mass="1.225946" pos="-0.011953 0.041065 -0.038437"
                          fullinertia="0.035549 0.029474 0.008627 -0.002117 -0.004037 0.000229"/>
                <joint name="joint5" axis="0 0 1" range="-2.8973 2.8973"/>
                <geom fromto="0 0 -0.26 0 0 -0.05" size="0.05"/>
                <geom fromto="0 0.08 -0.1 0 0.08 0.0" size="0.035"/>
                <body name="link6" quat="1 1 0 0">
                  <inertial mass="1.666555" pos="0.060149 -0.014117 -0.010517"
                            fullinertia="0.001964 0.004354 0.005433 0.000109 -0.001158 0.000341"/>
                  <joint name="joint6" axis="0 0 1" range="-0.0175 3.7525"/>
                  <geom fromto="0 0 -0.03 0 0 0.01" size="0.05"/>
                  <geom fromto="0 0 0 0.088 0 0" size="0.045"/>
                  <body name="link7" pos="0.088 0 0" quat="1 1 0 0">
                    <inertial mass="0.735522" pos="0.010517 -0.004252 0.061597"
                              fullinertia="0.012516 0.010027 0.004815 -0.000428 -0.001196 -0.000741"/>
                    <joint name="joint7" axis="0 0 1" range="-2.8973 2.8973"/>
                    <geom fromto="0 0 -0.02 0 0 0.08" size="0.045" rgba="0.25 0.25 0.25 1"/>
                    <body name="hand" pos="0 0 0.107" quat="0.9238795 0 0 -0.3826834">
                      <inertial mass="0.73" pos="-0.01 0 0.03" diaginertia="0.001 0.0025 0.0017"/>
                      <geom type="box" pos="0 0 0.02" size="0.025 0.095 0.02" contype="1" conaffinity="1" group="0"/>
                      <geom type="cylinder" pos="0 0 0.005" size="0.04 0.005" group="1"/>
                      <camera name="robot0_eye_in_hand" pos="0.05 0 0.01" euler="3.14159 0 -1.5708" fovy="75"/>
                      <site name="grip_site" pos="0 0 0.1034" size="0.008" rgba="1 0 0 0" group="1"/>
                      <body name="left_finger" pos="0 0 0.0584">
                        <inertial mass="0.015" pos="0 0.01 0.025" diaginertia="2.4e-06 2.4e-06 2.4e-07"/>
                        <joint name="finger_joint1" type="slide" axis="0 1 0" range="0 0.04" damping="10" armature="0.01"/>
                        <geom class="finger" pos="0 0.008 0.025" size="0.01 0.008 0.027"/>
                        <geom class="finger" name="left_pad" pos="0 0.0005 0.045" size="0.008 0.0015 0.01" rgba="0.45 0.2 0.2 1"/>
                      </body>
                      <body name="right_finger" pos="0 0 0.0584">
                        <inertial mass="0.015" pos="0 -0.01 0.025" diaginertia="2.4e-06 2.4e-06 2.4e-07"/>
                        <joint name="finger_joint2" type="slide" axis="0 1 0" range="-0.04 0" damping="10" armature="0.01"/>
                        <geom class="finger" pos="0 -0.008 0.025" size="0.01 0.008 0.027"/>
                        <geom class="finger" name="right_pad" pos="0 -0.0005 0.045" size="0.008 0.0015 0.01" rgba="0.45 0.2 0.2 1"/>
                      </body>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>

    <body name="cube" pos="0.05 -0.1 0.82">
      <freejoint name="cube_joint"/>
      <geom class="object" name="cube_geom" type="box" size="0.02 0.02 0.02" density="500" rgba="0.85 0.15 0.15 1"/>
    </body>
    <body name="plate" pos="0.05 0.15 0.805">
      <freejoint name="plate_joint"/>
      <geom class="object" name="plate_geom" type="cylinder" size="0.07 0.005" density="800" rgba="0.2 0.65 0.3 1"/>
      <geom class="object" name="plate_rim" type="cylinder" pos="0 0 0.004" size="0.075 0.002" density="800"
            rgba="0.15 0.5 0.25 1" contype="0" conaffinity="0"/>
    </body>
  </worldbody>

  <contact>
    <exclude body1="left_finger" body2="right_finger"/>
  </contact>

  <actuator>
    <motor name="torq_j1" joint="joint1" ctrlrange="-87 87"/>
    <motor name="torq_j2" joint="joint2" ctrlrange="-87 87"/>
    <motor name="torq_j3" joint="joint3" ctrlrange="-87 87"/>
    <motor name="torq_j4" joint="joint4" ctrlrange="-87 87"/>
    <motor name="torq_j5" joint="joint5" ctrlrange="-12 12"/>
    <motor name="torq_j6" joint="joint6" ctrlrange="-12 12"/>
    <motor name="torq_j7" joint="joint7" ctrlrange="-12 12"/>
    <position name="gripper_finger_j1" joint="finger_joint1" ctrlrange="0 0.04" kp="1000" forcerange="-20 20"/>
    <position name="gripper_finger_j2" joint="finger_joint2" ctrlrange="-0.04 0" kp="1000" forcerange="-20 20"/>
  </actuator>

  <keyframe>
    <!-- robosuite's Panda init_qpos: [0, pi/16, 0, -pi/2 - pi/3, 0, pi - 0.2, pi/4]. -->
    <key name="home" qpos="0 0.19635 0 -2.61799 0 2.94159 0.785398 0.04 -0.04
                           0.05 -0.1 0.82 1 0 0 0  0.05 0.15 0.805 1 0 0 0"
         ctrl="0 0 0 0 0 0 0 0.04 -0.04"/>
  </keyframe>
</mujoco>
