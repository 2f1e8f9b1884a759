<!--
  AMP humanoid (TeamHOI spec section 1), written by the TeamHOI project from the figures in
  teamhoi/sim/humanoid_spec.py; tests/unit/test_sim_asset.py checks this file against them.

  15 bodies in spec order (pelvis, torso, head, right arm, left arm, right leg, left leg),
  28 hinge DoF named as humanoid_spec.DOF_NAMES. A 3-DoF joint is three hinges x, y, z in
  sequence on the same body (spec 6 relies on that order). Angles are in radians (the degree
  figures are in comments) so that attaching this spec into a scene cannot mix units.

  Actuation: one MuJoCo `position` actuator per hinge: force = kp (ctrl - q) - kv qdot,
  clamped to the reference's torque limit (forcerange). This is the reference's PD law with
  zero target velocity; with the implicitfast integrator MuJoCo integrates the kv term
  implicitly; kp is explicit, which is why the scene needs a 1/180 s step (teamhoi/sim/scene.py).
  Explicit PD torques (motor actuators, torque computed in Python) were rejected: for the
  ankle kd dt / I = 40 * (1/180) / 0.011 = 20, ten times explicit damping's stability limit
  of 2, and they would need a Python call every substep.
  ctrl is the PD target (offset + scale * a, humanoid_spec.pd_action_scale_offset()); it is
  deliberately not limited, since the spec's scale lets targets exceed the joint range.

  Contacts: friction 1 on every geom (spec 1); MuJoCo excludes parent-child pairs, other
  self-collisions are on (as in the reference, whose humanoid collision filter is 0).

  Joint limits: solreflimit time constant 0.0112 s (about 2 x the 1/180 s physics step, the
  stiffest MuJoCo allows) and solimplimit 0.95..0.99, stiffer than MuJoCo defaults (0.02 s,
  0.9..0.95): with the defaults random PD targets beyond the range (the spec scale allows
  up to 1.2 x the largest limit) pushed hips ~0.5 rad past their limits (p99), with these
  ~0.25 rad. The reference (PhysX) has hard limits.
-->
<mujoco model="amp_humanoid">
  <compiler angle="radian" inertiafromgeom="true"/>
  <default>
    <joint type="hinge" limited="true" damping="0.1" solreflimit="0.0112 1" solimplimit="0.95 0.99 0.001"/>
    <geom condim="3" friction="1.0 0.005 0.0001" rgba="0.8 0.6 0.4 1"/>
    <position ctrllimited="false"/>
  </default>
  <worldbody>
    <body name="pelvis" pos="0 0 0.89">
      <freejoint name="root"/>
      <geom name="pelvis" type="sphere" size="0.09" pos="0 0 0.07" density="2226"/>
      <geom name="upper_waist" type="sphere" size="0.07" pos="0 0 0.205" density="2226"/>
      <body name="torso" pos="0 0 0.236151">
        <joint name="abdomen_x" axis="1 0 0" range="-1.047198 1.047198" armature="0.02"/>  <!-- -60..60 deg -->
        <joint name="abdomen_y" axis="0 1 0" range="-1.047198 1.570796" armature="0.02"/>  <!-- -60..90 deg -->
        <joint name="abdomen_z" axis="0 0 1" range="-0.872665 0.872665" armature="0.02"/>  <!-- -50..50 deg -->
        <geom name="torso" type="sphere" size="0.11" pos="0 0 0.12" density="1794"/>
        <geom name="right_clavicle" type="capsule" size="0.045" fromto="-0.0060 -0.0458 0.2288 -0.0168 -0.1282 0.2376" density="1100"/>
        <geom name="left_clavicle" type="capsule" size="0.045" fromto="-0.0060 0.0458 0.2288 -0.0168 0.1282 0.2376" density="1100"/>
        <body name="head" pos="0 0 0.223894">
          <joint name="neck_x" axis="1 0 0" range="-0.872665 0.872665" armature="0.01"/>  <!-- -50..50 deg -->
          <joint name="neck_y" axis="0 1 0" range="-0.698132 1.047198" armature="0.01"/>  <!-- -40..60 deg -->
          <joint name="neck_z" axis="0 0 1" range="-0.785398 0.785398" armature="0.01"/>  <!-- -45..45 deg -->
          <geom name="head" type="sphere" size="0.095" pos="0 0 0.175" density="1081"/>
        </body>
        <body name="right_upper_arm" pos="-0.02405 -0.18311 0.2435">
          <joint name="right_shoulder_x" axis="1 0 0" range="-3.141593 0.785398" armature="0.02"/>  <!-- -180..45 deg -->
          <joint name="right_shoulder_y" axis="0 1 0" range="-3.141593 1.047198" armature="0.02"/>  <!-- -180..60 deg -->
          <joint name="right_shoulder_z" axis="0 0 1" range="-1.570796 1.570796" armature="0.02"/>  <!-- -90..90 deg -->
          <geom name="right_upper_arm" type="capsule" size="0.045" fromto="0 0 -0.05 0 0 -0.23" density="982"/>
          <body name="right_lower_arm" pos="0 0 -0.274788">
            <joint name="right_elbow" axis="0 1 0" range="-2.792527 0.000000" armature="0.01"/>  <!-- -160..0 deg -->
            <geom name="right_lower_arm" type="capsule" size="0.04" fromto="0 0 -0.0525 0 0 -0.1875" density="1056"/>
            <body name="right_hand" pos="0 0 -0.258947">
              <geom name="right_hand" type="sphere" size="0.04" pos="0 0 0" density="1865"/>
            </body>
          </body>
        </body>
        <body name="left_upper_arm" pos="-0.02405 0.18311 0.2435">
          <joint name="left_shoulder_x" axis="1 0 0" range="-0.785398 3.141593" armature="0.02"/>  <!-- -45..180 deg -->
          <joint name="left_shoulder_y" axis="0 1 0" range="-3.141593 1.047198" armature="0.02"/>  <!-- -180..60 deg -->
          <joint name="left_shoulder_z" axis="0 0 1" range="-1.570796 1.570796" armature="0.02"/>  <!-- -90..90 deg -->
          <geom name="left_upper_arm" type="capsule" size="0.045" fromto="0 0 -0.05 0 0 -0.23" density="982"/>
          <body name="left_lower_arm" pos="0 0 -0.274788">
            <joint name="left_elbow" axis="0 1 0" range="-2.792527 0.000000" armature="0.01"/>  <!-- -160..0 deg -->
            <geom name="left_lower_arm" type="capsule" size="0.04" fromto="0 0 -0.0525 0 0 -0.1875" density="1056"/>
            <body name="left_hand" pos="0 0 -0.258947">
              <geom name="left_hand" type="sphere" size="0.04" pos="0 0 0" density="1865"/>
            </body>
          </body>
        </body>
      </body>
      <body name="right_thigh" pos="0 -0.084887 0">
        <joint name="right_hip_x" axis="1 0 0" range="-1.047198 0.261799" armature="0.02"/>  <!-- -60..15 deg -->
        <joint name="right_hip_y" axis="0 1 0" range="-2.443461 1.047198" armature="0.02"/>  <!-- -140..60 deg -->
        <joint name="right_hip_z" axis="0 0 1" range="-1.047198 0.610865" armature="0.02"/>  <!-- -60..35 deg -->
        <geom name="right_thigh" type="capsule" size="0.055" fromto="0 0 -0.06 0 0 -0.36" density="1269"/>
        <body name="right_shin" pos="0 0 -0.421546">
          <joint name="right_knee" axis="0 1 0" range="0.000000 2.792527" armature="0.02"/>  <!-- 0..160 deg -->
          <geom name="right_shin" type="capsule" size="0.05" fromto="0 0 -0.045 0 0 -0.355" density="1014"/>
          <body name="right_foot" pos="0 0 -0.40987">
            <joint name="right_ankle_x" axis="1 0 0" range="-0.523599 0.523599" armature="0.01"/>  <!-- -30..30 deg -->
            <joint name="right_ankle_y" axis="0 1 0" range="-0.959931 0.959931" armature="0.01"/>  <!-- -55..55 deg -->
            <joint name="right_ankle_z" axis="0 0 1" range="-0.698132 0.698132" armature="0.01"/>  <!-- -40..40 deg -->
            <geom name="right_foot" type="box" size="0.0885 0.045 0.0275" pos="0.045 0 -0.0225" density="1141"/>
          </body>
        </body>
      </body>
      <body name="left_thigh" pos="0 0.084887 0">
        <joint name="left_hip_x" axis="1 0 0" range="-0.261799 1.047198" armature="0.02"/>  <!-- -15..60 deg -->
        <joint name="left_hip_y" axis="0 1 0" range="-2.443461 1.047198" armature="0.02"/>  <!-- -140..60 deg -->
        <joint name="left_hip_z" axis="0 0 1" range="-0.610865 1.047198" armature="0.02"/>  <!-- -35..60 deg -->
        <geom name="left_thigh" type="capsule" size="0.055" fromto="0 0 -0.06 0 0 -0.36" density="1269"/>
        <body name="left_shin" pos="0 0 -0.421546">
          <joint name="left_knee" axis="0 1 0" range="0.000000 2.792527" armature="0.02"/>  <!-- 0..160 deg -->
          <geom name="left_shin" type="capsule" size="0.05" fromto="0 0 -0.045 0 0 -0.355" density="1014"/>
          <body name="left_foot" pos="0 0 -0.40987">
            <joint name="left_ankle_x" axis="1 0 0" range="-0.523599 0.523599" armature="0.01"/>  <!-- -30..30 deg -->
            <joint name="left_ankle_y" axis="0 1 0" range="-0.959931 0.959931" armature="0.01"/>  <!-- -55..55 deg -->
            <joint name="left_ankle_z" axis="0 0 1" range="-0.698132 0.698132" armature="0.01"/>  <!-- -40..40 deg -->
            <geom name="left_foot" type="box" size="0.0885 0.045 0.0275" pos="0.045 0 -0.0225" density="1141"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <position name="abdomen_x" joint="abdomen_x" kp="1000" kv="100" forcelimited="true" forcerange="-200 200"/>
    <position name="abdomen_y" joint="abdomen_y" kp="1000" kv="100" forcelimited="true" forcerange="-200 200"/>
    <position name="abdomen_z" joint="abdomen_z" kp="1000" kv="100" forcelimited="true" forcerange="-200 200"/>
    <position name="neck_x" joint="neck_x" kp="100" kv="10" forcelimited="true" forcerange="-50 50"/>
    <position name="neck_y" joint="neck_y" kp="100" kv="10" forcelimited="true" forcerange="-50 50"/>
    <position name="neck_z" joint="neck_z" kp="100" kv="10" forcelimited="true" forcerange="-50 50"/>
    <position name="right_shoulder_x" joint="right_shoulder_x" kp="400" kv="40" forcelimited="true" forcerange="-100 100"/>
    <position name="right_shoulder_y" joint="right_shoulder_y" kp="400" kv="40" forcelimited="true" forcerange="-100 100"/>
    <position name="right_shoulder_z" joint="right_shoulder_z" kp="400" kv="40" forcelimited="true" forcerange="-100 100"/>
    <position name="right_elbow" joint="right_elbow" kp="300" kv="30" forcelimited="true" forcerange="-70 70"/>
    <position name="left_shoulder_x" joint="left_shoulder_x" kp="400" kv="40" forcelimited="true" forcerange="-100 100"/>
    <position name="left_shoulder_y" joint="left_shoulder_y" kp="400" kv="40" forcelimited="true" forcerange="-100 100"/>
    <position name="left_shoulder_z" joint="left_shoulder_z" kp="400" kv="40" forcelimited="true" forcerange="-100 100"/>
    <position name="left_elbow" joint="left_elbow" kp="300" kv="30" forcelimited="true" forcerange="-70 70"/>
    <position name="right_hip_x" joint="right_hip_x" kp="500" kv="50" forcelimited="true" forcerange="-200 200"/>
    <position name="right_hip_y" joint="right_hip_y" kp="500" kv="50" forcelimited="true" forcerange="-200 200"/>
    <position name="right_hip_z" joint="right_hip_z" kp="500" kv="50" forcelimited="true" forcerange="-200 200"/>
    <position name="right_knee" joint="right_knee" kp="500" kv="50" forcelimited="true" forcerange="-150 150"/>
    <position name="right_ankle_x" joint="right_ankle_x" kp="400" kv="40" forcelimited="true" forcerange="-90 90"/>
    <position name="right_ankle_y" joint="right_ankle_y" kp="400" kv="40" forcelimited="true" forcerange="-90 90"/>
    <position name="right_ankle_z" joint="right_ankle_z" kp="400" kv="40" forcelimited="true" forcerange="-90 90"/>
    <position name="left_hip_x" joint="left_hip_x" kp="500" kv="50" forcelimited="true" forcerange="-200 200"/>
    <position name="left_hip_y" joint="left_hip_y" kp="500" kv="50" forcelimited="true" forcerange="-200 200"/>
    <position name="left_hip_z" joint="left_hip_z" kp="500" kv="50" forcelimited="true" forcerange="-200 200"/>
    <position name="left_knee" joint="left_knee" kp="500" kv="50" forcelimited="true" forcerange="-150 150"/>
    <position name="left_ankle_x" joint="left_ankle_x" kp="400" kv="40" forcelimited="true" forcerange="-90 90"/>
    <position name="left_ankle_y" joint="left_ankle_y" kp="400" kv="40" forcelimited="true" forcerange="-90 90"/>
    <position name="left_ankle_z" joint="left_ankle_z" kp="400" kv="40" forcelimited="true" forcerange="-90 90"/>
  </actuator>
</mujoco>
