<!--
  Canadarm-like 7-DoF inspection arm with an end-effector LiDAR (see README.md in this folder).

  Conventions
  - compiler angle="radian": joint ranges below are in radians (degrees in the comments). A station
    builder that loads this file with mujoco.MjSpec.from_file inherits this setting, so any euler /
    axisangle it adds is read in radians too.
  - One root body `arm_base` at the origin, no joint; its local +z is the mount's outward normal.
    The builder sets its pos/quat to the mount pose. The mount surface lies at z <= 0 in this frame.
  - Collision geoms: capsules, group 1, contype = conaffinity = 1, margin 0.05 (the IK clearance).
    At q = 0 every collision geom lies at z >= 0.26.
  - Visual-only geoms: group 2, contype = conaffinity = 0 (pedestal, motor rings, sensor head box).
  - Site `lidar`: +z boresight (viewing direction), +x horizontal scan axis, +y vertical scan axis.
  - Zero gravity, no actuators: qpos is set kinematically.
-->
<mujoco model="canadarm">
  <compiler angle="radian" autolimits="true"/>
  <option gravity="0 0 0"/>

  <asset>
    <material name="arm_boom" rgba="0.94 0.94 0.92 1"/>
    <material name="arm_housing" rgba="0.55 0.57 0.60 1"/>
    <material name="arm_ring" rgba="0.35 0.37 0.40 1"/>
    <material name="arm_sensor" rgba="0.08 0.08 0.10 1"/>
    <material name="arm_lens" rgba="0.10 0.25 0.45 1"/>
  </asset>

  <default>
    <!-- Named child classes only: the main default class (used by station geoms) is untouched. -->
    <default class="arm">
      <joint type="hinge" limited="true" damping="0" armature="0"/>
      <default class="arm_collision">
        <geom type="capsule" group="1" contype="1" conaffinity="1" margin="0.05"
              material="arm_housing"/>
        <default class="arm_boom">
          <geom material="arm_boom"/>
        </default>
        <default class="arm_sensor">
          <geom material="arm_sensor"/>
        </default>
      </default>
      <default class="arm_visual">
        <geom group="2" contype="0" conaffinity="0" margin="0.05" material="arm_ring"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="arm_base" pos="0 0 0" childclass="arm">
      <!-- Visual pedestal / grapple fixture, z in [-0.1, 0.25]; welded: no collision. -->
      <geom name="arm_pedestal" class="arm_visual" type="cylinder" size="0.24 0.175"
            pos="0 0 0.075"/>

      <!-- Joint 1: shoulder roll about the mount normal, 0.30 m above the mount. -->
      <body name="shoulder_roll_link" pos="0 0 0.30">
        <!-- range +-270 deg -->
        <joint name="shoulder_roll" axis="0 0 1" range="-4.71238898 4.71238898"/>
        <geom name="arm_shoulder_roll_ring" class="arm_visual" type="cylinder" size="0.17 0.05"
              pos="0 0 0.03"/>
        <geom name="arm_shoulder_roll_housing" class="arm_collision" size="0.14"
              fromto="0 0 0.10  0 0 0.22"/>

        <!-- Joint 2: shoulder yaw about x, 0.30 m further out. -->
        <body name="shoulder_yaw_link" pos="0 0 0.30">
          <!-- range +-170 deg -->
          <joint name="shoulder_yaw" axis="1 0 0" range="-2.96705973 2.96705973"/>
          <geom name="arm_shoulder_yaw_housing" class="arm_collision" size="0.13"
                fromto="-0.17 0 0  0.17 0 0"/>
          <geom name="arm_shoulder_yaw_strut" class="arm_collision" size="0.10"
                fromto="0 0 0  0 0 0.20"/>

          <!-- Joint 3: shoulder pitch about y, 0.30 m further out; carries the upper boom. -->
          <body name="upper_arm" pos="0 0 0.30">
            <!-- range +-170 deg -->
            <joint name="shoulder_pitch" axis="0 1 0" range="-2.96705973 2.96705973"/>
            <geom name="arm_shoulder_pitch_housing" class="arm_collision" size="0.13"
                  fromto="0 -0.17 0  0 0.17 0"/>
            <geom name="arm_upper_boom" class="arm_boom" size="0.11"
                  fromto="0 0 0.25  0 0 3.35"/>

            <!-- Joint 4: elbow pitch about y, 3.6 m along the upper boom; lower boom. -->
            <body name="lower_arm" pos="0 0 3.60">
              <!-- range +-160 deg -->
              <joint name="elbow_pitch" axis="0 1 0" range="-2.79252680 2.79252680"/>
              <geom name="arm_elbow_housing" class="arm_collision" size="0.14"
                    fromto="0 -0.17 0  0 0.17 0"/>
              <geom name="arm_lower_boom" class="arm_boom" size="0.11"
                    fromto="0 0 0.25  0 0 3.20"/>

              <!-- Joint 5: wrist pitch about y, 3.6 m along the lower boom. -->
              <body name="wrist_pitch_link" pos="0 0 3.60">
                <!-- range +-170 deg -->
                <joint name="wrist_pitch" axis="0 1 0" range="-2.96705973 2.96705973"/>
                <geom name="arm_wrist_pitch_housing" class="arm_collision" size="0.11"
                      fromto="0 -0.14 0  0 0.14 0"/>
                <geom name="arm_wrist_pitch_strut" class="arm_collision" size="0.09"
                      fromto="0 0 0  0 0 0.15"/>

                <!-- Joint 6: wrist yaw about x, 0.25 m further out. -->
                <body name="wrist_yaw_link" pos="0 0 0.25">
                  <!-- range +-170 deg -->
                  <joint name="wrist_yaw" axis="1 0 0" range="-2.96705973 2.96705973"/>
                  <geom name="arm_wrist_yaw_housing" class="arm_collision" size="0.11"
                        fromto="-0.14 0 0  0.14 0 0"/>
                  <geom name="arm_wrist_yaw_strut" class="arm_collision" size="0.09"
                        fromto="0 0 0  0 0 0.15"/>

                  <!-- Joint 7: wrist roll about the tool axis, 0.25 m further out;
                       carries the LiDAR head. -->
                  <body name="end_effector" pos="0 0 0.25">
                    <!-- range +-270 deg -->
                    <joint name="wrist_roll" axis="0 0 1" range="-4.71238898 4.71238898"/>
                    <geom name="arm_wrist_roll_housing" class="arm_collision" size="0.10"
                          fromto="0 0 0  0 0 0.08"/>
                    <geom name="arm_sensor_head" class="arm_sensor" size="0.085"
                          fromto="0 0 0.17  0 0 0.215"/>
                    <geom name="arm_sensor_box" class="arm_visual" type="box"
                          size="0.06 0.05 0.06" pos="0 0 0.23" material="arm_sensor"/>
                    <geom name="arm_sensor_lens" class="arm_visual" type="cylinder"
                          size="0.035 0.006" pos="0 0 0.292" material="arm_lens"/>
                    <!-- LiDAR frame: +z boresight, +x horizontal scan axis, +y vertical scan axis.
                         8.6 m from the shoulder-roll joint when the arm is straight (q = 0). -->
                    <site name="lidar" pos="0 0 0.30" size="0.02" group="3" rgba="1 0.2 0.1 1"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <contact>
    <!-- Joint clusters: the real shoulder / wrist joint assemblies are built to clear each other
         over their full range; our simple capsules would overlap at extreme angles. -->
    <exclude name="arm_shoulder_cluster" body1="shoulder_roll_link" body2="upper_arm"/>
    <exclude name="arm_wrist_cluster" body1="wrist_pitch_link" body2="end_effector"/>
  </contact>
</mujoco>
