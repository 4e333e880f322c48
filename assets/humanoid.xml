<!-- The 21-joint humanoid of the dm_control suite with position (PD) actuators ("HumanoidPC"),
     re-written for hsdjax and tuned for MJX. Bodies, geoms, joints and joint defaults follow
     dm_control; each actuator is a PD servo force = kp * (centre + halfrange * u - q), u in [-1, 1],
     with no velocity term and |force| <= kp (hsd3 reference, section 2.2). In MuJoCo terms:
     gainprm = kp * halfrange, biasprm = (kp * centre, -kp, 0), angles in radians.
     Robot geoms collide with the floor (and obstacles) only, not with each other: see assets/README.md
     for this and the other physics settings, with measurements. -->
<mujoco model="humanoid">
  <compiler angle="degree"/>
  <!-- 5 substeps of 5 ms make one 25 ms control step (`substeps` in hsdjax/robots/humanoid.py). -->
  <option timestep="0.005" iterations="4" ls_iterations="8" solver="Newton">
    <flag eulerdamp="disable"/>
  </option>
  <!-- MJX only (MuJoCo C ignores it): keep the 24 deepest of the candidate contacts per
       condim, so an obstacle pool does not multiply the constraint solver's rows; 24 is 3x the
       most seen at once (8) in random-action rollouts of every task (assets/README.md). -->
  <custom>
    <numeric name="max_contact_points" data="24"/>
  </custom>
  <statistic extent="2" center="0 0 1"/>

  <default>
    <motor ctrlrange="-1 1" ctrllimited="true"/>
    <general ctrlrange="-1 1" ctrllimited="true" forcelimited="true" biastype="affine" gaintype="fixed"/>
    <default class="body">
      <geom type="capsule" condim="1" friction="0.7" solimp="0.9 0.99 0.003" solref="0.015 1"
            contype="1" conaffinity="0" rgba="0.7 0.5 0.3 1"/>
      <joint type="hinge" damping="0.2" stiffness="1" armature="0.01" limited="true" solimplimit="0 0.99 0.01"/>
      <default class="big_joint">
        <joint damping="5" stiffness="10"/>
        <default class="big_stiff_joint">
          <joint stiffness="20"/>
        </default>
      </default>
    </default>
  </default>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.1 0.2 0.3" rgb2="0.2 0.3 0.4"
             width="300" height="300" mark="edge" markrgb="0.2 0.3 0.4"/>
    <material name="grid" texture="grid" texrepeat="1 1" texuniform="true" reflectance="0.2"/>
  </asset>

  <worldbody>
    <light name="light" pos="0 0 6" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="100 100 0.2" material="grid" contype="1" conaffinity="1"/>
    <body name="torso" pos="0 0 1.3" childclass="body">
      <camera name="side" pos="0 -3 0" xyaxes="1 0 0 0 0 1" mode="trackcom"/>
      <freejoint name="root"/>
      <geom name="torso" fromto="0 -0.07 0 0 0.07 0" size="0.07"/>
      <geom name="upper_waist" fromto="-0.01 -0.06 -0.12 -0.01 0.06 -0.12" size="0.06"/>
      <body name="head" pos="0 0 0.19">
        <geom name="head" type="sphere" size="0.09"/>
      </body>
      <body name="lower_waist" pos="-0.01 0 -0.26" quat="1.000 0 -0.002 0">
        <geom name="lower_waist" fromto="0 -0.06 0 0 0.06 0" size="0.06"/>
        <joint name="abdomen_z" pos="0 0 0.065" axis="0 0 1" range="-45 45" class="big_stiff_joint"/>
        <joint name="abdomen_y" pos="0 0 0.065" axis="0 1 0" range="-75 30" class="big_joint"/>
        <body name="pelvis" pos="0 0 -0.165" quat="1.000 0 -0.002 0">
          <joint name="abdomen_x" pos="0 0 0.1" axis="1 0 0" range="-35 35" class="big_joint"/>
          <geom name="butt" fromto="-0.02 -0.07 0 -0.02 0.07 0" size="0.09"/>
          <body name="right_thigh" pos="0 -0.1 -0.04">
            <joint name="right_hip_x" axis="1 0 0" range="-25 5" class="big_joint"/>
            <joint name="right_hip_z" axis="0 0 1" range="-60 35" class="big_joint"/>
            <joint name="right_hip_y" axis="0 1 0" range="-110 20" class="big_stiff_joint"/>
            <geom name="right_thigh" fromto="0 0 0 0 0.01 -0.34" size="0.06"/>
            <body name="right_shin" pos="0 0.01 -0.403">
              <joint name="right_knee" pos="0 0 0.02" axis="0 -1 0" range="-160 2"/>
              <geom name="right_shin" fromto="0 0 0 0 0 -0.3" size="0.049"/>
              <body name="right_foot" pos="0 0 -0.39">
                <joint name="right_ankle_y" pos="0 0 0.08" axis="0 1 0" range="-50 50" stiffness="6"/>
                <joint name="right_ankle_x" pos="0 0 0.04" axis="1 0 0.5" range="-50 50" stiffness="3"/>
                <geom name="right_right_foot" fromto="-0.07 -0.02 0 0.14 -0.04 0" size="0.027"/>
                <geom name="left_right_foot" fromto="-0.07 0 0 0.14 0.02 0" size="0.027"/>
              </body>
            </body>
          </body>
          <body name="left_thigh" pos="0 0.1 -0.04">
            <joint name="left_hip_x" axis="-1 0 0" range="-25 5" class="big_joint"/>
            <joint name="left_hip_z" axis="0 0 -1" range="-60 35" class="big_joint"/>
            <joint name="left_hip_y" axis="0 1 0" range="-120 20" class="big_stiff_joint"/>
            <geom name="left_thigh" fromto="0 0 0 0 -0.01 -0.34" size="0.06"/>
            <body name="left_shin" pos="0 -0.01 -0.403">
              <joint name="left_knee" pos="0 0 0.02" axis="0 -1 0" range="-160 2"/>
              <geom name="left_shin" fromto="0 0 0 0 0 -0.3" size="0.049"/>
              <body name="left_foot" pos="0 0 -0.39">
                <joint name="left_ankle_y" pos="0 0 0.08" axis="0 1 0" range="-50 50" stiffness="6"/>
                <joint name="left_ankle_x" pos="0 0 0.04" axis="1 0 0.5" range="-50 50" stiffness="3"/>
                <geom name="left_left_foot" fromto="-0.07 0.02 0 0.14 0.04 0" size="0.027"/>
                <geom name="right_left_foot" fromto="-0.07 0 0 0.14 -0.02 0" size="0.027"/>
              </body>
            </body>
          </body>
        </body>
      </body>
      <body name="right_upper_arm" pos="0 -0.17 0.06">
        <joint name="right_shoulder1" axis="2 1 1" range="-85 60"/>
        <joint name="right_shoulder2" axis="0 -1 1" range="-85 60"/>
        <geom name="right_upper_arm" fromto="0 0 0 0.16 -0.16 -0.16" size="0.04"/>
        <body name="right_lower_arm" pos="0.18 -0.18 -0.18">
          <joint name="right_elbow" axis="0 -1 1" range="-90 50" stiffness="0"/>
          <geom name="right_lower_arm" fromto="0.01 0.01 0.01 0.17 0.17 0.17" size="0.031"/>
          <body name="right_hand" pos="0.18 0.18 0.18">
            <geom name="right_hand" type="sphere" size="0.04"/>
          </body>
        </body>
      </body>
      <body name="left_upper_arm" pos="0 0.17 0.06">
        <joint name="left_shoulder1" axis="2 -1 1" range="-60 85"/>
        <joint name="left_shoulder2" axis="0 1 1" range="-60 85"/>
        <geom name="left_upper_arm" fromto="0 0 0 0.16 0.16 -0.16" size="0.04"/>
        <body name="left_lower_arm" pos="0.18 0.18 -0.18">
          <joint name="left_elbow" axis="0 -1 -1" range="-90 50" stiffness="0"/>
          <geom name="left_lower_arm" fromto="0.01 -0.01 0.01 0.17 -0.17 0.17" size="0.031"/>
          <body name="left_hand" pos="0.18 -0.18 0.18">
            <geom name="left_hand" type="sphere" size="0.04"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <general name="abdomen_y" joint="abdomen_y" gainprm="36.6519" biasprm="-15.708 -40 0" forcerange="-40 40"/>  <!-- kp 40, target -22.5 +- 52.5 deg -->
    <general name="abdomen_z" joint="abdomen_z" gainprm="31.4159" biasprm="0 -40 0" forcerange="-40 40"/>  <!-- kp 40, target 0 +- 45 deg -->
    <general name="abdomen_x" joint="abdomen_x" gainprm="24.4346" biasprm="0 -40 0" forcerange="-40 40"/>  <!-- kp 40, target 0 +- 35 deg -->
    <general name="right_hip_x" joint="right_hip_x" gainprm="10.472" biasprm="-6.98132 -40 0" forcerange="-40 40"/>  <!-- kp 40, target -10 +- 15 deg -->
    <general name="right_hip_z" joint="right_hip_z" gainprm="33.1613" biasprm="-8.72665 -40 0" forcerange="-40 40"/>  <!-- kp 40, target -12.5 +- 47.5 deg -->
    <general name="right_hip_y" joint="right_hip_y" gainprm="136.136" biasprm="-94.2478 -120 0" forcerange="-120 120"/>  <!-- kp 120, target -45 +- 65 deg -->
    <general name="right_knee" joint="right_knee" gainprm="113.097" biasprm="-110.305 -80 0" forcerange="-80 80"/>  <!-- kp 80, target -79 +- 81 deg -->
    <general name="right_ankle_x" joint="right_ankle_x" gainprm="17.4533" biasprm="0 -20 0" forcerange="-20 20"/>  <!-- kp 20, target 0 +- 50 deg -->
    <general name="right_ankle_y" joint="right_ankle_y" gainprm="17.4533" biasprm="0 -20 0" forcerange="-20 20"/>  <!-- kp 20, target 0 +- 50 deg -->
    <general name="left_hip_x" joint="left_hip_x" gainprm="10.472" biasprm="-6.98132 -40 0" forcerange="-40 40"/>  <!-- kp 40, target -10 +- 15 deg -->
    <general name="left_hip_z" joint="left_hip_z" gainprm="33.1613" biasprm="-8.72665 -40 0" forcerange="-40 40"/>  <!-- kp 40, target -12.5 +- 47.5 deg -->
    <general name="left_hip_y" joint="left_hip_y" gainprm="146.608" biasprm="-104.72 -120 0" forcerange="-120 120"/>  <!-- kp 120, target -50 +- 70 deg -->
    <general name="left_knee" joint="left_knee" gainprm="113.097" biasprm="-110.305 -80 0" forcerange="-80 80"/>  <!-- kp 80, target -79 +- 81 deg -->
    <general name="left_ankle_x" joint="left_ankle_x" gainprm="17.4533" biasprm="0 -20 0" forcerange="-20 20"/>  <!-- kp 20, target 0 +- 50 deg -->
    <general name="left_ankle_y" joint="left_ankle_y" gainprm="17.4533" biasprm="0 -20 0" forcerange="-20 20"/>  <!-- kp 20, target 0 +- 50 deg -->
    <general name="right_shoulder1" joint="right_shoulder1" gainprm="25.3073" biasprm="-4.36332 -20 0" forcerange="-20 20"/>  <!-- kp 20, target -12.5 +- 72.5 deg -->
    <general name="right_shoulder2" joint="right_shoulder2" gainprm="25.3073" biasprm="-4.36332 -20 0" forcerange="-20 20"/>  <!-- kp 20, target -12.5 +- 72.5 deg -->
    <general name="right_elbow" joint="right_elbow" gainprm="48.8692" biasprm="-13.9626 -40 0" forcerange="-40 40"/>  <!-- kp 40, target -20 +- 70 deg -->
    <general name="left_shoulder1" joint="left_shoulder1" gainprm="25.3073" biasprm="4.36332 -20 0" forcerange="-20 20"/>  <!-- kp 20, target 12.5 +- 72.5 deg -->
    <general name="left_shoulder2" joint="left_shoulder2" gainprm="25.3073" biasprm="4.36332 -20 0" forcerange="-20 20"/>  <!-- kp 20, target 12.5 +- 72.5 deg -->
    <general name="left_elbow" joint="left_elbow" gainprm="48.8692" biasprm="-13.9626 -40 0" forcerange="-40 40"/>  <!-- kp 40, target -20 +- 70 deg -->
  </actuator>
</mujoco>
