<!--
  Inspire RH56DFX right hand (6 actuators, 12 hinges), palm UP on a fixed base, and a 2 cm
  labelled 10 g cube. For the MHSA-CL-PPO flip task (face A up -> face E up).

  SOURCES
  [M] MuJoCo Menagerie, inspire_hand/right_hand.xml (google-deepmind/mujoco_menagerie,
      BSD-3-Clause, Copyright DeepMind): every body offset (pos/quat), joint axis and joint
      range of the kinematic tree below is copied from it verbatim (our joint names).
  [U] dex-urdf, robots/hands/inspire_hand/inspire_hand_right.urdf (dexsuite/dex-urdf): link
      masses, centres of mass and inertia tensors (same link frames as [M]), fingertip points
      (index/ring 45 mm, middle 48 mm, little 37 mm beyond the distal joint; thumb tip
      (0.0202 0.0140 -0.006) in the thumb distal frame), the palm's primitive collision boxes,
      and the finger pad surfaces (palmar faces of its collision meshes: proximal link
      x = -0.010, distal link x = -0.006 in the link frames). [U]'s base frame = [M]'s base frame
      + (-0.002, -0.0316, 0) (checked on all six joint origins).
  [D] Inspire RH56DFX datasheet and published measurements (collected in the project's
      shared/notes/mjx-and-hand-facts.md): rated fingertip force 10 N (fingers), 15 N (thumb);
      measured ~7 N index/middle, ~13 N thumb; joint speed fingers 260 deg/s, thumb flexion
      70 deg/s, thumb rotation 107 deg/s (full finger close ~0.4 s); total mass 540 g, palm
      ~140 g, finger links ~4 g; command-to-motion latency ~66 ms (applied by the env, not here).

  COUPLING. [M] writes <joint joint1="proximal" joint2="distal" polycoef="0 r ..."> with the
  actuator on the proximal joint, i.e. proximal = r * distal, distal = proximal / r. But [M]'s
  own ranges say distal = r * proximal: index 1.82/1.62 = 1.12, ring 1.75/1.62 = 1.08, little
  1.87/1.62 = 1.15, thumb distal 0.77/0.68 = 1.13 (each distal range is r times its proximal
  range, so the full curl reaches both limits only with distal = r * proximal). We use that:
  joint1 = the dependent (distal / thumb_mid / thumb_dist) joint, joint2 = the actuated one,
  polycoef "0 r 0 0 0" => joint1 = r * joint2, r = 1.13 index, 1.13 middle, 1.08 ring,
  1.15 little; thumb_mid = 1.00 * thumb_flex, thumb_dist = 1.13 * thumb_flex.

  FRAMES. World = palm frame: origin on the palm's top (palmar) surface at the centre of the
  front palm block (site palm_center), +z out of the palm (up; gravity -z), +x along the
  extended fingers (towards the fingertips), +y towards the little finger (the thumb is on the
  -y side: a right hand seen palm-up). [M]'s base frame maps onto it by x_b -> -z, y_b -> -x,
  z_b -> +y, plus the offset of body "hand" below. Landmarks (palm frame, m):
    front palm block (cube rests here): x -0.020 .. 0.020, y -0.041 .. 0.041, top z = 0
    thenar / wrist block behind it:     x -0.060 .. -0.020, top z = +0.0066 (a 6.6 mm step)
    finger knuckle axes (proximal joints): x = 0.0285, z = -0.0164; extended finger pads at
      z = -0.0064 (proximal) and -0.0078 (distal): 6-8 mm below the palm plane
    finger centre lines y = -0.026 (index), -0.007 (middle), 0.013 (ring), 0.032 (little)
    thumb rotation axis at (-0.039, -0.0205, 0.0009)

  COLLISION. Primitive geoms only (no meshes, no mesh assets): the palm = 2 boxes ([U]), each
  finger link = 1 capsule fitted to [U]'s pad surface and tip point, thumb = 3 capsules. Hand
  geoms have contype 2 / conaffinity 1, the cube contype 1 / conaffinity 2, so only cube<->hand
  pairs exist (13 pairs: 2 box-box, 11 capsule-box). Visual-only geoms have contype 0 and
  conaffinity 0 and mass 0.

  Units: SI (m, kg, s, N, rad).
-->
<mujoco model="rh56dfx_cube">
  <compiler angle="radian" autolimits="true"/>

  <!-- sim dt 5 ms, 4 substeps per 20 ms control step (env). Newton, few iterations, pyramidal
       cones: the MJX speed recipe. Integrator: see docs/task_design_notes.md (measured). -->
  <option timestep="0.005" iterations="4" ls_iterations="8" solver="Newton" cone="pyramidal"
          integrator="Euler" gravity="0 0 -9.81">
    <flag eulerdamp="disable"/>
  </option>

  <custom>
    <numeric name="max_contact_points" data="16"/>
    <numeric name="max_geom_pairs" data="13"/>
  </custom>

  <visual>
    <headlight ambient="0.2 0.2 0.2" diffuse="0.3 0.3 0.3" specular="0.05 0.05 0.05"/>
    <quality shadowsize="4096"/>
  </visual>

  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.78 0.84 0.92" rgb2="0.35 0.40 0.48"
             width="256" height="256"/>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.80 0.80 0.80" rgb2="0.66 0.66 0.70"
             width="256" height="256"/>
    <material name="floor" texture="grid" texrepeat="8 8" reflectance="0"/>
    <material name="shell" rgba="0.12 0.12 0.13 1" specular="0.3"/>
    <material name="link" rgba="0.90 0.90 0.92 1" specular="0.2"/>
    <material name="pad" rgba="0.20 0.20 0.22 1"/>
    <!-- Face labels: A +z (up at start), E +x (up after the 90 degree flip), C -x, B +y, D -y,
         F -z. -->
    <texture name="face_A" type="2d" file="assets/face_A.png"/>
    <texture name="face_B" type="2d" file="assets/face_B.png"/>
    <texture name="face_C" type="2d" file="assets/face_C.png"/>
    <texture name="face_D" type="2d" file="assets/face_D.png"/>
    <texture name="face_E" type="2d" file="assets/face_E.png"/>
    <texture name="face_F" type="2d" file="assets/face_F.png"/>
    <material name="face_A" texture="face_A"/>
    <material name="face_B" texture="face_B"/>
    <material name="face_C" texture="face_C"/>
    <material name="face_D" texture="face_D"/>
    <material name="face_E" texture="face_E"/>
    <material name="face_F" texture="face_F"/>
  </asset>

  <default>
    <default class="hand">
      <!-- Finger links carry rubber pads ([U] README: "2 links + rubber pads"): mu 1.0 against
           plastic. Contacts use the larger of the two geoms' friction (MuJoCo default). -->
      <geom contype="2" conaffinity="1" condim="3" friction="1.0 0.005 0.0001" material="pad"
            solref="0.01 1" solimp="0.95 0.99 0.001"/>
      <!-- Armature: reflected inertia of the geared linear actuator (lead screw, not
           back-drivable in the real hand); sets the servo's bandwidth with kp, see below. -->
      <joint type="hinge" damping="0.02" armature="0.002" frictionloss="0.002"/>
      <default class="palm">
        <!-- Hard plastic palm shell: mu 0.5. -->
        <geom type="box" friction="0.5 0.005 0.0001" material="shell"/>
      </default>
      <!-- Torque caps = fingertip force x distance joint -> fingertip (extended) [D][U]:
           index/middle/ring 7 N (measured; rated 10 N) x 0.077 m = 0.54 N m; little 7 N x
           0.069 m = 0.48 N m. -->
      <default class="finger_prox">
        <joint axis="0 0 1" range="0 1.62" actuatorfrcrange="-0.54 0.54"/>
        <geom type="capsule" size="0.008" material="link"/>
      </default>
      <default class="finger_dist">
        <joint axis="0 0 1" armature="0.0005"/>
        <geom type="capsule" size="0.0058"/>
      </default>
      <default class="thumb">
        <geom type="capsule" material="link"/>
      </default>
      <default class="visual">
        <geom contype="0" conaffinity="0" group="1" density="0" mass="0"/>
      </default>
    </default>
    <default class="cube_face">
      <geom type="box" contype="0" conaffinity="0" group="1" size="0.0098 0.0098 0.0004"
            density="0" mass="0"/>
    </default>
  </default>

  <worldbody>
    <light pos="0.0 -0.15 0.35" dir="0 0.4 -1" diffuse="0.6 0.6 0.6" specular="0.2 0.2 0.2"
           castshadow="true"/>
    <light pos="-0.2 0.1 0.3" dir="0.5 -0.2 -1" diffuse="0.3 0.3 0.3" castshadow="false"/>
    <geom name="table" type="plane" size="0.3 0.3 0.01" pos="0 0 -0.15" material="floor"
          contype="0" conaffinity="0"/>
    <!-- Cameras aimed at the cube region (front of the palm), all from the little-finger (+y)
         side, away from the thumb: overview = hand and cube from the fingertips' side and above
         (faces A, B, E visible); closeup = the cube large; side = looking along -y, in the
         flip's plane (E turns from facing +x to facing up); top = plan view. -->
    <camera name="overview" pos="0.140 0.120 0.150" xyaxes="-0.651 0.759 0 -0.463 -0.397 0.792"
            fovy="40"/>
    <camera name="closeup" pos="0.075 0.060 0.060" xyaxes="-0.625 0.781 0 -0.398 -0.318 0.860"
            fovy="35"/>
    <camera name="side" pos="0.012 0.150 0.040" xyaxes="-1 0 0 0 -0.170 0.985" fovy="35"/>
    <camera name="top" pos="0.012 0 0.28" xyaxes="1 0 0 0 1 0" fovy="35"/>

    <!-- The hand in [M]'s base frame, rotated palm-up (x_b -> -z, y_b -> -x, z_b -> +y) and
         shifted so that the front palm block's top surface centre is the world origin. -->
    <body name="hand" pos="-0.0765 0 -0.0141" xyaxes="0 0 -1 -1 0 0" childclass="hand">
      <!-- Fixed base. Total hand 540 g [D]; the moving links ([U]) weigh 50.4 g, the rest
           (palm shell 141 g [U] + actuators, electronics and wrist flange) is in this body. -->
      <inertial pos="-0.0005 -0.0344 0.0020" mass="0.4896" diaginertia="6e-4 4e-4 4e-4"/>
      <!-- Palm: [U]'s two palm boxes shifted into [M]'s base frame by (+0.002, +0.0316, 0).
           Front block (the cube's resting surface): centre (0.002, -0.0765, 0), size 0.0322 x
           0.040 x 0.0814. Thenar/wrist block: centre (-0.0012, -0.0366, 0), 0.0391 x 0.040 x
           0.0814 (6.6 mm proud of the front block on the palmar side). -->
      <geom name="palm" class="palm" pos="0.002 -0.0765 0" size="0.0161 0.020 0.0407"/>
      <geom name="palm_rear" class="palm" pos="-0.0012 -0.0366 0" size="0.01955 0.020 0.0407"/>
      <geom name="wrist_v" class="visual" type="cylinder" pos="0.002 -0.0030 0"
            euler="1.5708 0 0" size="0.028 0.014" material="shell"/>
      <!-- Axes cancel the body's rotation: the palm frame is the world frame. -->
      <site name="palm_center" pos="-0.0141 -0.0765 0" xyaxes="0 -1 0 0 0 1" size="0.002" rgba="1 0 0 0"/>

      <!-- Thumb ([M] bodies r_thumb_proximal_1 .. r_thumb_distal; inertials [U]). -->
      <body name="thumb_base" pos="-0.0150 -0.0375 -0.0205" quat="0.5 0.5 -0.5 0.5">
        <inertial pos="-0.0048064 0.0009382 -0.00757" mass="0.0018869"
                  fullinertia="5.816e-08 7.9161e-08 6.7433e-08 1.4539e-08 4.491e-09 -1.8727e-09"/>
        <!-- Thumb rotation: 13 N (measured thumb force) x 0.097 m (axis -> tip, thumb extended) = 1.26 N m. -->
        <joint name="thumb_rot" axis="0 0 -1" range="0 1.30" actuatorfrcrange="-1.26 1.26"/>
        <geom name="thumb_base_v" class="visual" type="capsule" fromto="0 0 -0.008 -0.009 0.011 -0.008"
              size="0.007" material="shell"/>
        <body name="thumb_prox" pos="-0.009 0.011 -0.009" quat="0.1 0.1 0.7 0.7">
          <inertial pos="0.021932 0.012785 -0.0080386" mass="0.0066075"
                    fullinertia="1.5686e-06 1.7353e-06 2.786e-06 -7.8296e-07 8.9143e-10 -1.0191e-09"/>
          <!-- Thumb flexion: 13 N (measured) x 0.104 m (joint -> tip) = 1.35 N m. -->
          <joint name="thumb_flex" axis="0 0 1" range="0 0.68" actuatorfrcrange="-1.35 1.35"/>
          <geom name="thumb_prox" class="thumb" fromto="0.004 0.003 -0.008 0.044 0.0345 -0.008"
                size="0.008"/>
          <body name="thumb_mid" pos="0.04407 0.034553 -0.0008">
            <inertial pos="0.0095544 -0.0016282 -0.0071997" mass="0.0037847"
                      fullinertia="3.6981e-07 3.2394e-07 4.6531e-07 -9.8581e-08 -4.7469e-12 1.0939e-12"/>
            <joint name="thumb_mid" axis="0 0 1" range="0 0.68" armature="0.0005"/>
            <geom name="thumb_mid" class="thumb" fromto="0 0 -0.007 0.0202 0.0102 -0.007"
                  size="0.0075"/>
            <body name="thumb_dist" pos="0.020248 0.010156 -0.0012">
              <inertial pos="0.0092888 0.0049529 -0.0060033" mass="0.0033441"
                        fullinertia="1.3632e-07 1.4052e-07 2.0026e-07 -5.6788e-08 -9.2764e-11 -1.2283e-10"/>
              <joint name="thumb_dist" axis="0 0 1" range="0 0.77" armature="0.0005"/>
              <geom name="thumb_dist" class="thumb" fromto="0 0 -0.006 0.0155 0.0107 -0.006"
                    size="0.0065" material="pad"/>
            </body>
          </body>
        </body>
      </body>

      <!-- Fingers ([M] bodies r_*_proximal / r_*_distal; inertials [U]). Proximal capsule r 8 mm
           on x = -0.002 (pad face at x = -0.010 [U]); distal capsule r 5.8 mm on x = -0.0005
           (pad face -0.0063), ending at [U]'s fingertip point. -->
      <body name="index_prox" pos="0.0023 -0.10493 -0.032268" quat="0.01745 -0.99985 0.0 0.0">
        <inertial pos="0.0012259 0.011942 -0.0060001" mass="0.0042403"
                  fullinertia="6.6232e-07 2.1146e-07 6.9398e-07 -1.5775e-08 1.8515e-12 -5.0828e-12"/>
        <joint name="index_prox" class="finger_prox"/>
        <geom name="index_prox" class="finger_prox" fromto="-0.002 0.0 -0.006 -0.002 0.028 -0.006"/>
        <body name="index_dist" pos="-0.0026138 0.032026 -0.001">
          <inertial pos="0.0019697 0.019589 -0.005" mass="0.0045683"
                    fullinertia="7.6111e-07 9.6076e-08 7.8179e-07 8.7637e-08 -3.7751e-13 9.9444e-13"/>
          <joint name="index_dist" class="finger_dist" range="0 1.82"/>
          <geom name="index_dist" class="finger_dist" fromto="-0.0005 0.004 -0.005 -0.0005 0.0392 -0.005"/>
        </body>
      </body>
      <body name="middle_prox" pos="0.0022853 -0.1055 -0.01295" quat="0 -1 0.0 0.0">
        <inertial pos="0.001297 0.011934 -0.0060001" mass="0.0042403"
                  fullinertia="6.6211e-07 2.1167e-07 6.9397e-07 -1.8461e-08 1.8002e-12 -6.6808e-12"/>
        <joint name="middle_prox" class="finger_prox"/>
        <geom name="middle_prox" class="finger_prox" fromto="-0.002 0.0 -0.006 -0.002 0.028 -0.006"/>
        <body name="middle_dist" pos="-0.0024229 0.032041 -0.001">
          <inertial pos="0.001921 0.020796 -0.005" mass="0.0050396"
                    fullinertia="9.5822e-07 1.0646e-07 9.8384e-07 1.1425e-07 -2.4791e-12 5.9173e-12"/>
          <joint name="middle_dist" class="finger_dist" range="0 1.82"/>
          <geom name="middle_dist" class="finger_dist" fromto="-0.0005 0.004 -0.005 -0.0005 0.0422 -0.005"/>
        </body>
      </body>
      <body name="ring_prox" pos="0.0022853 -0.10531 0.0062872" quat="0.02619 0.99966 0.0 0.0">
        <inertial pos="0.001297 0.011934 -0.0060002" mass="0.0042403"
                  fullinertia="6.6211e-07 2.1167e-07 6.9397e-07 -1.8461e-08 1.5793e-12 -6.6868e-12"/>
        <joint name="ring_prox" class="finger_prox"/>
        <geom name="ring_prox" class="finger_prox" fromto="-0.002 0.0 -0.006 -0.002 0.028 -0.006"/>
        <body name="ring_dist" pos="-0.0024229 0.032041 -0.001">
          <inertial pos="0.0021753 0.019567 -0.005" mass="0.0045683"
                    fullinertia="7.6286e-07 9.431e-08 7.8177e-07 8.0635e-08 -6.1562e-13 5.8619e-13"/>
          <joint name="ring_dist" class="finger_dist" range="0 1.75"/>
          <geom name="ring_dist" class="finger_dist" fromto="-0.0005 0.004 -0.005 -0.0005 0.0392 -0.005"/>
        </body>
      </body>
      <body name="little_prox" pos="0.0022853 -0.10411 0.025488" quat="0.05232 0.99863 0.0 0.0">
        <inertial pos="0.001297 0.011934 -0.0060001" mass="0.0042403"
                  fullinertia="6.6211e-07 2.1167e-07 6.9397e-07 -1.8461e-08 1.6907e-12 -6.9334e-12"/>
        <joint name="little_prox" class="finger_prox" actuatorfrcrange="-0.48 0.48"/>
        <geom name="little_prox" class="finger_prox" fromto="-0.002 0.0 -0.006 -0.002 0.028 -0.006"/>
        <body name="little_dist" pos="-0.0024229 0.032041 -0.001">
          <inertial pos="0.0024748 0.016203 -0.0050031" mass="0.0035996"
                    fullinertia="4.3913e-07 7.0247e-08 4.4867e-07 4.1418e-08 3.7168e-11 5.8613e-11"/>
          <joint name="little_dist" class="finger_dist" range="0 1.87"/>
          <geom name="little_dist" class="finger_dist" fromto="-0.0005 0.004 -0.005 -0.0005 0.0312 -0.005"/>
        </body>
      </body>
    </body>

    <!-- Cube: 2 cm ABS cube, exactly 10 g (the collision box carries the mass; the face plates
         have mass 0). ABS-on-plastic mu 0.4; against the rubber pads the contact takes the
         pads' 1.0. -->
    <body name="cube" pos="0 0 0.0103">
      <freejoint name="cube"/>
      <geom name="cube" type="box" size="0.01 0.01 0.01" mass="0.01" rgba="0.95 0.95 0.95 1"
            contype="1" conaffinity="2" condim="3" friction="0.4 0.005 0.0001"
            solref="0.01 1" solimp="0.95 0.99 0.001"/>
      <geom name="face_A" class="cube_face" pos="0 0 0.0098" material="face_A"/>
      <geom name="face_F" class="cube_face" pos="0 0 -0.0098" euler="3.14159265 0 0"
            material="face_F"/>
      <geom name="face_E" class="cube_face" pos="0.0098 0 0" euler="0 1.5707963 0"
            material="face_E"/>
      <geom name="face_C" class="cube_face" pos="-0.0098 0 0" euler="0 -1.5707963 0"
            material="face_C"/>
      <geom name="face_B" class="cube_face" pos="0 0.0098 0" euler="-1.5707963 0 0"
            material="face_B"/>
      <geom name="face_D" class="cube_face" pos="0 -0.0098 0" euler="1.5707963 0 0"
            material="face_D"/>
      <site name="cube_center" pos="0 0 0" size="0.001" rgba="0 0 0 0"/>
    </body>
  </worldbody>

  <equality>
    <!-- joint1 (dependent) = r * joint2 (actuated); see COUPLING above. solref 10 ms = 2 dt. -->
    <joint joint1="thumb_mid" joint2="thumb_flex" polycoef="0 1.00 0 0 0" solref="0.01 1"/>
    <joint joint1="thumb_dist" joint2="thumb_flex" polycoef="0 1.13 0 0 0" solref="0.01 1"/>
    <joint joint1="index_dist" joint2="index_prox" polycoef="0 1.13 0 0 0" solref="0.01 1"/>
    <joint joint1="middle_dist" joint2="middle_prox" polycoef="0 1.13 0 0 0" solref="0.01 1"/>
    <joint joint1="ring_dist" joint2="ring_prox" polycoef="0 1.08 0 0 0" solref="0.01 1"/>
    <joint joint1="little_dist" joint2="little_prox" polycoef="0 1.15 0 0 0" solref="0.01 1"/>
  </equality>

  <actuator>
    <!-- Servo per actuated joint: tau = kp (q* - q) + kv (qd* - qd), clamped to the joint's
         actuatorfrcrange (the torque caps above). kp 10 N m/rad: the finger's cap (0.54 N m) is
         reached at 3 deg of error, a stiff position servo like the real (non-back-drivable)
         hand; kv 0.25 N m s/rad ~ critical damping with armature 0.002 (2 sqrt(kp I) = 0.28).
         Measured with the env's target slew at the speed caps: full finger close 0 -> 95 % in
         0.34 s (datasheet: ~0.4 s), thumb flexion 0.54 s, rotation 0.66 s; tracking lag < 0.05
         rad; stable with Euler (eulerdamp off) at dt 5 ms: kv dt / armature = 0.63 < 2.
         kp/kv are set on each actuator (actuator defaults share one slot across position and
         velocity shortcuts, so a class default would mix them up).
         First 6: position targets (ctrl = q*, rad); last 6: velocity targets (ctrl = qd*,
         rad/s). Speed caps [D], enforced by the env (target slew + velocity clip): fingers
         260 deg/s = 4.538 rad/s, thumb flexion 70 deg/s = 1.222 rad/s, thumb rotation
         107 deg/s = 1.868 rad/s; the ctrlranges below are those caps. -->
    <position name="thumb_rot_p" joint="thumb_rot" kp="10" ctrlrange="0 1.30"/>
    <position name="thumb_flex_p" joint="thumb_flex" kp="10" ctrlrange="0 0.68"/>
    <position name="index_p" joint="index_prox" kp="10" ctrlrange="0 1.62"/>
    <position name="middle_p" joint="middle_prox" kp="10" ctrlrange="0 1.62"/>
    <position name="ring_p" joint="ring_prox" kp="10" ctrlrange="0 1.62"/>
    <position name="little_p" joint="little_prox" kp="10" ctrlrange="0 1.62"/>
    <velocity name="thumb_rot_v" joint="thumb_rot" kv="0.25" ctrlrange="-1.868 1.868"/>
    <velocity name="thumb_flex_v" joint="thumb_flex" kv="0.25" ctrlrange="-1.222 1.222"/>
    <velocity name="index_v" joint="index_prox" kv="0.25" ctrlrange="-4.538 4.538"/>
    <velocity name="middle_v" joint="middle_prox" kv="0.25" ctrlrange="-4.538 4.538"/>
    <velocity name="ring_v" joint="ring_prox" kv="0.25" ctrlrange="-4.538 4.538"/>
    <velocity name="little_v" joint="little_prox" kv="0.25" ctrlrange="-4.538 4.538"/>
  </actuator>
</mujoco>
