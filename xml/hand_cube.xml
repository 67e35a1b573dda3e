<!--
  Underactuated 6-actuator hand (palm up, fixed base) and a 2 cm labelled cube.

  Kinematics follow the Inspire RH56 family: thumb rotation + thumb flexion, and one flexion
  actuator per finger (index, middle, ring, little) that drives a coupled distal joint through
  <equality><joint>. The dependent joint is joint1 (the distal one): joint1 = ratio * joint2.
  Coupling ratios and joint ranges are the RH56DFX figures (MuJoCo Menagerie inspire_hand, BSD-3):
  distal/proximal 1.13 (thumb distal, index, middle), 1.08 (ring), 1.15 (little), thumb middle 1.0;
  ranges thumb rotation 0..1.30, thumb flexion 0..0.68, finger proximal 0..1.62, distal 0..1.8.

  Only MJX-supported features: hinge/free joints, position + velocity actuators, joint
  equalities, primitive collision geoms (boxes, capsules). Hand geoms (contype 2, conaffinity 1)
  never collide with each other; only cube<->hand pairs are generated (cube contype 1,
  conaffinity 2), i.e. 12 pairs: palm box-box + 11 capsule-box.

  Units: SI (m, kg, s, N, rad).
-->
<mujoco model="underactuated_hand_cube">
  <compiler angle="radian" autolimits="true"/>

  <!-- sim dt 5 ms; the env steps 4 substeps per 20 ms control step. Newton with few iterations
       and pyramidal cones is the MJX speed recipe (MJX docs); Euler with eulerdamp disabled is
       stable here because damping*dt/armature = (0.05+0.05)*0.005/0.002 = 0.25 << 2. -->
  <option timestep="0.005" iterations="4" ls_iterations="8" solver="Newton" cone="pyramidal"
          integrator="Euler" gravity="0 0 -9.81">
    <flag eulerdamp="disable"/>
  </option>

  <custom>
    <!-- MJX: cap the contacts it allocates per collision function and the pairs it checks. -->
    <numeric name="max_contact_points" data="16"/>
    <numeric name="max_geom_pairs" data="12"/>
  </custom>

  <visual>
    <!-- Softer headlight than the default so that top-down views do not wash out. -->
    <headlight ambient="0.2 0.2 0.2" diffuse="0.3 0.3 0.3" specular="0.05 0.05 0.05"/>
    <quality shadowsize="4096"/>
  </visual>

  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.78 0.84 0.92" rgb2="0.35 0.40 0.48"
             width="256" height="256"/>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.80 0.80 0.80" rgb2="0.66 0.66 0.70"
             width="256" height="256"/>
    <material name="floor" texture="grid" texrepeat="8 8" reflectance="0"/>
    <material name="skin" rgba="0.20 0.22 0.26 1"/>
    <material name="pad" rgba="0.35 0.37 0.42 1"/>
    <material name="palm" rgba="0.50 0.53 0.58 1" specular="0.2"/>
    <!-- Face labels: one texture per face (A..F). A is +z (up at start), E is +x (faces the
         fingers at start; up after the 90 degree flip), C -x, B +y, D -y, F -z. -->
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
      <!-- Silicone finger pads / rubber palm: mu ~ 1.0 against ABS plastic (typical). -->
      <geom contype="2" conaffinity="1" condim="3" friction="1.0 0.005 0.0001" material="skin"
            solref="0.01 1" solimp="0.95 0.99 0.001"/>
      <!-- Damping and reflected rotor inertia of a small geared linear actuator (RH56-class):
           damping 0.05 N m s/rad, armature 0.002 kg m^2. Torque cap: RH56DFX fingers give
           ~10 N at the tip (~0.5 N m at the proximal joint); we cap at 0.5 N m (thumb 0.8). -->
      <joint type="hinge" damping="0.05" armature="0.002" frictionloss="0.001"/>
      <!-- ctrl = [q*, qdot*]: position kp (q*-q) and velocity kv (qdot*-qdot) per joint. -->
      <position kp="1.0" kv="0"/>
      <velocity kv="0.05"/>
      <default class="finger_prox">
        <joint axis="0 -1 0" range="0 1.62" actuatorfrcrange="-0.5 0.5"/>
      </default>
      <default class="finger_dist">
        <joint axis="0 -1 0" range="0 1.8"/>
      </default>
      <default class="visual">
        <geom contype="0" conaffinity="0" group="1"/>
      </default>
    </default>
    <default class="cube_face">
      <geom type="box" contype="0" conaffinity="0" group="1" size="0.0098 0.0098 0.0004"/>
    </default>
  </default>

  <worldbody>
    <light pos="0.05 -0.15 0.35" dir="-0.2 0.4 -1" diffuse="0.6 0.6 0.6" specular="0.2 0.2 0.2"
           castshadow="true"/>
    <light pos="-0.2 0.1 0.3" dir="0.5 -0.2 -1" diffuse="0.3 0.3 0.3" castshadow="false"/>
    <!-- Visual-only table far below the palm: a dropped cube falls past it, it has no contacts. -->
    <geom name="table" type="plane" size="0.3 0.3 0.01" pos="0 0 -0.12" material="floor"
          contype="0" conaffinity="0"/>
    <!-- Cameras (scripts/render.py): overview = the hand from the fingertips' side and above
         (faces A, D, E visible); closeup = the cube large (A on top, D towards the camera, E
         towards the fingers; E on top after the flip); side = along +y, in the flip's plane;
         top = plan view. -->
    <camera name="overview" pos="0.139 -0.109 0.149" xyaxes="0.737 0.676 0 -0.458 0.500 0.735"
            fovy="40"/>
    <camera name="closeup" pos="0.078 -0.054 0.061" xyaxes="0.872 0.490 0 -0.252 0.448 0.858"
            fovy="35"/>
    <camera name="side" pos="0.045 -0.101 0.033" xyaxes="1 0 0 0 0.148 0.989" fovy="35"/>
    <camera name="top" pos="0.02 0 0.28" xyaxes="1 0 0 0 1 0" fovy="35"/>

    <!-- Fixed base: forearm stub under the palm (visual). -->
    <body name="palm" pos="0 0 0" childclass="hand">
      <geom name="forearm" class="visual" type="capsule" fromto="-0.09 0 -0.022 -0.05 0 -0.022"
            size="0.024" material="skin"/>
      <!-- Palm: 9 x 8.4 x 2 cm box, top surface at z = 0 (the palm plane). -->
      <geom name="palm" type="box" size="0.045 0.042 0.01" pos="0 0 -0.01" material="palm"/>
      <site name="palm_center" pos="0 0 0" size="0.002" rgba="1 0 0 0"/>

      <!-- Thumb: mounted on the +y side of the palm near the wrist. thumb_rot turns the
           flexion plane from the palm plane towards vertical (opposition): positive thumb_rot
           makes thumb_flex curl the thumb up, above the palm (axis -x; with +x it curled down
           through the palm, 4.7 cm below its top surface at full rotation and flexion). -->
      <body name="thumb_base" pos="-0.02 0.046 -0.006" euler="0 0 0.6">
        <joint name="thumb_rot" axis="-1 0 0" range="0 1.30" actuatorfrcrange="-0.8 0.8"/>
        <geom name="thumb_base_v" class="visual" type="capsule" fromto="0 0 0 0.012 0 0"
              size="0.009"/>
        <body name="thumb_prox" pos="0.012 0 0">
          <joint name="thumb_flex" axis="0 0 -1" range="0 0.68" actuatorfrcrange="-0.8 0.8"/>
          <geom name="thumb_prox" type="capsule" fromto="0 0 0 0.03 0 0" size="0.008"/>
          <body name="thumb_mid" pos="0.03 0 0">
            <joint name="thumb_mid" axis="0 0 -1" range="0 0.68"/>
            <geom name="thumb_mid" type="capsule" fromto="0 0 0 0.024 0 0" size="0.0075"/>
            <body name="thumb_dist" pos="0.024 0 0">
              <joint name="thumb_dist" axis="0 0 -1" range="0 0.77"/>
              <geom name="thumb_dist" type="capsule" fromto="0 0 0 0.02 0 0" size="0.007"
                    material="pad"/>
            </body>
          </body>
        </body>
      </body>

      <!-- Fingers along +x from the palm's front edge (x = 0.045), capsule tops flush with the
           palm plane when extended, so the cube can rest across palm and proximal links. -->
      <body name="index_prox" pos="0.045 0.027 -0.0075">
        <joint name="index_prox" class="finger_prox"/>
        <geom name="index_prox" type="capsule" fromto="0 0 0 0.040 0 0" size="0.0075"/>
        <body name="index_dist" pos="0.040 0 0">
          <joint name="index_dist" class="finger_dist"/>
          <geom name="index_dist" type="capsule" fromto="0 0 0 0.032 0 0" size="0.0068"
                material="pad"/>
        </body>
      </body>
      <body name="middle_prox" pos="0.045 0.009 -0.0075">
        <joint name="middle_prox" class="finger_prox"/>
        <geom name="middle_prox" type="capsule" fromto="0 0 0 0.043 0 0" size="0.0075"/>
        <body name="middle_dist" pos="0.043 0 0">
          <joint name="middle_dist" class="finger_dist"/>
          <geom name="middle_dist" type="capsule" fromto="0 0 0 0.034 0 0" size="0.0068"
                material="pad"/>
        </body>
      </body>
      <body name="ring_prox" pos="0.045 -0.009 -0.0075">
        <joint name="ring_prox" class="finger_prox"/>
        <geom name="ring_prox" type="capsule" fromto="0 0 0 0.040 0 0" size="0.0075"/>
        <body name="ring_dist" pos="0.040 0 0">
          <joint name="ring_dist" class="finger_dist"/>
          <geom name="ring_dist" type="capsule" fromto="0 0 0 0.032 0 0" size="0.0068"
                material="pad"/>
        </body>
      </body>
      <body name="little_prox" pos="0.045 -0.027 -0.0075">
        <joint name="little_prox" class="finger_prox"/>
        <geom name="little_prox" type="capsule" fromto="0 0 0 0.034 0 0" size="0.007"/>
        <body name="little_dist" pos="0.034 0 0">
          <joint name="little_dist" class="finger_dist"/>
          <geom name="little_dist" type="capsule" fromto="0 0 0 0.027 0 0" size="0.0063"
                material="pad"/>
        </body>
      </body>
    </body>

    <!-- Cube: 2 cm ABS cube, 10 g (1.25 g/cm^3 solid ABS would be 10 g for 8 cm^3). Starts
         face A up, straddling the palm's front edge and the index/middle proximal links. -->
    <body name="cube" pos="0.049 0.018 0.01">
      <freejoint name="cube"/>
      <geom name="cube" type="box" size="0.01 0.01 0.01" mass="0.01" rgba="0.95 0.95 0.95 1"
            contype="1" conaffinity="2" condim="3" friction="0.5 0.005 0.0001"
            solref="0.01 1" solimp="0.95 0.99 0.001"/>
      <!-- Per-face labelled visual plates (no collision): A +z, F -z, E +x, C -x, B +y, D -y. -->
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
    <!-- joint1 (dependent) = ratio * joint2 (actuated). Soft but stiff: solref 5 ms. -->
    <joint joint1="thumb_mid" joint2="thumb_flex" polycoef="0 1.00 0 0 0" solref="0.01 1"/>
    <joint joint1="thumb_dist" joint2="thumb_flex" polycoef="0 1.13 0 0 0" solref="0.01 1"/>
    <joint joint1="index_dist" joint2="index_prox" polycoef="0 1.13 0 0 0" solref="0.01 1"/>
    <joint joint1="middle_dist" joint2="middle_prox" polycoef="0 1.13 0 0 0" solref="0.01 1"/>
    <joint joint1="ring_dist" joint2="ring_prox" polycoef="0 1.08 0 0 0" solref="0.01 1"/>
    <joint joint1="little_dist" joint2="little_prox" polycoef="0 1.15 0 0 0" solref="0.01 1"/>
  </equality>

  <actuator>
    <!-- First 6: position targets (ctrl = q*); last 6: velocity targets (ctrl = qdot*). The env
         maps action[:6] in [-1,1] to each joint's range and action[6:] to +-2 rad/s. -->
    <position name="thumb_rot_p" joint="thumb_rot" class="hand" ctrlrange="0 1.30"/>
    <position name="thumb_flex_p" joint="thumb_flex" class="hand" ctrlrange="0 0.68"/>
    <position name="index_p" joint="index_prox" class="hand" ctrlrange="0 1.62"/>
    <position name="middle_p" joint="middle_prox" class="hand" ctrlrange="0 1.62"/>
    <position name="ring_p" joint="ring_prox" class="hand" ctrlrange="0 1.62"/>
    <position name="little_p" joint="little_prox" class="hand" ctrlrange="0 1.62"/>
    <velocity name="thumb_rot_v" joint="thumb_rot" class="hand" ctrlrange="-2 2"/>
    <velocity name="thumb_flex_v" joint="thumb_flex" class="hand" ctrlrange="-2 2"/>
    <velocity name="index_v" joint="index_prox" class="hand" ctrlrange="-2 2"/>
    <velocity name="middle_v" joint="middle_prox" class="hand" ctrlrange="-2 2"/>
    <velocity name="ring_v" joint="ring_prox" class="hand" ctrlrange="-2 2"/>
    <velocity name="little_v" joint="little_prox" class="hand" ctrlrange="-2 2"/>
  </actuator>
</mujoco>
