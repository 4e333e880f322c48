<!-- Planar walker of the dm_control suite, re-written for hsdjax and tuned for MJX.
     Dimensions, masses, joint ranges and gears follow dm_control (hsd3 reference, section 2.1).
     The root slide joints use `ref` so that qpos equals the torso's world position:
     qpos[0] = rootz (torso height), qpos[1] = rootx, qpos[2] = rooty (pitch).
     Physics settings are explained, with measurements, in assets/README.md. -->
<mujoco model="walker">
  <compiler angle="degree"/>
  <!-- 5 substeps of 5 ms make one 25 ms control step (`substeps` in hsdjax/robots/walker.py). -->
  <option timestep="0.005" iterations="4" ls_iterations="8" solver="Newton">
    <flag eulerdamp="disable"/>
  </option>
  <!-- MJX only (MuJoCo C ignores it): keep the 16 deepest of the candidate contacts per
       condim, so an obstacle pool does not multiply the constraint solver's rows; 16 is 2.7x
       the most seen at once (6) in random-action rollouts of every task (assets/README.md). -->
  <custom>
    <numeric name="max_contact_points" data="16"/>
  </custom>

  <!-- The robot's geom defaults sit in class "walker", as the published scene scopes the
       robot's own: the floor and the tasks' obstacles keep MuJoCo's default friction (1, 0.005, 0.0001),
       and a contact takes the larger of its two geoms' frictions, so the feet slide at 1.0. -->
  <default>
    <joint damping="0.1" armature="0.01" limited="true" solimplimit="0 0.99 0.01"/>
    <motor ctrlrange="-1 1" ctrllimited="true"/>
    <default class="walker">
      <geom type="capsule" contype="1" conaffinity="0" friction="0.7 0.1 0.1" rgba="0.7 0.5 0.3 1"/>
      <joint axis="0 -1 0"/>
    </default>
  </default>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.1 0.2 0.3" rgb2="0.2 0.3 0.4"
             width="300" height="300" mark="edge" markrgb="0.2 0.3 0.4"/>
    <material name="grid" texture="grid" texrepeat="1 1" texuniform="true" reflectance="0.2"/>
  </asset>

  <worldbody>
    <light name="light" pos="0 0 6" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="100 100 0.2" material="grid" conaffinity="1"/>
    <body name="torso" pos="0 0 1.3" childclass="walker">
      <camera name="side" pos="0 -3 0" xyaxes="1 0 0 0 0 1" mode="trackcom"/>
      <joint name="rootz" type="slide" axis="0 0 1" ref="1.3" limited="false" armature="0" damping="0"/>
      <joint name="rootx" type="slide" axis="1 0 0" limited="false" armature="0" damping="0"/>
      <joint name="rooty" type="hinge" axis="0 1 0" limited="false" armature="0" damping="0"/>
      <geom name="torso" size="0.07 0.3"/>
      <body name="right_thigh" pos="0 -0.05 -0.3">
        <joint name="right_hip" range="-20 100"/>
        <geom name="right_thigh" pos="0 0 -0.225" size="0.05 0.225"/>
        <body name="right_leg" pos="0 0 -0.7">
          <joint name="right_knee" pos="0 0 0.25" range="-150 0"/>
          <geom name="right_leg" size="0.04 0.25"/>
          <body name="right_foot" pos="0.06 0 -0.25">
            <joint name="right_ankle" pos="-0.06 0 0" range="-45 45"/>
            <geom name="right_foot" zaxis="1 0 0" size="0.05 0.1"/>
          </body>
        </body>
      </body>
      <body name="left_thigh" pos="0 0.05 -0.3">
        <joint name="left_hip" range="-20 100"/>
        <geom name="left_thigh" pos="0 0 -0.225" size="0.05 0.225"/>
        <body name="left_leg" pos="0 0 -0.7">
          <joint name="left_knee" pos="0 0 0.25" range="-150 0"/>
          <geom name="left_leg" size="0.04 0.25"/>
          <body name="left_foot" pos="0.06 0 -0.25">
            <joint name="left_ankle" pos="-0.06 0 0" range="-45 45"/>
            <geom name="left_foot" zaxis="1 0 0" size="0.05 0.1"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="right_hip" joint="right_hip" gear="100"/>
    <motor name="right_knee" joint="right_knee" gear="50"/>
    <motor name="right_ankle" joint="right_ankle" gear="20"/>
    <motor name="left_hip" joint="left_hip" gear="100"/>
    <motor name="left_knee" joint="left_knee" gear="50"/>
    <motor name="left_ankle" joint="left_ankle" gear="20"/>
  </actuator>
</mujoco>
