<!-- Ragno-like hexapod (Belter, paper §2; SPEC §1). Numbers mirror src/foothold/robot.py
     (tests/test_robot.py checks that they agree). Units: m, kg, rad, N·m.
     Only the sphere feet collide (contype 0 / conaffinity 1); the terrain geom added by
     foothold.sim has contype 1 / conaffinity 0, so feet touch terrain and nothing else. -->
<mujoco model="ragno">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast" cone="pyramidal" impratio="10"
          solver="Newton" iterations="10" ls_iterations="5"/>
  <default>
    <joint type="hinge" armature="0.002" damping="0.01"/>
    <position kp="10" kv="0.3" forcerange="-0.9 0.9"/>
    <geom contype="0" conaffinity="0" rgba="0.3 0.3 0.35 1"/>
    <default class="link">
      <geom type="capsule" size="0.006"/>
    </default>
    <default class="foot">
      <geom type="sphere" size="0.008" contype="0" conaffinity="1" condim="3"
            friction="0.6 0.005 0.0001" solref="0.005 1" solimp="0.95 0.99 0.001" rgba="0.8 0.3 0.2 1"/>
    </default>
  </default>
  <worldbody>
    <light pos="0 0 1" dir="0 0 -1"/>
    <body name="trunk" pos="0 0 0.06">
      <freejoint name="root"/>
      <geom name="trunk" type="box" size="0.11 0.065 0.015" mass="1.105" rgba="0.2 0.4 0.7 1"/>
      <site name="imu" pos="0 0 0" size="0.01"/>
    <body name="LF_coxa" pos="0.09 0.05 0" euler="0 0 1.0584068665">
      <joint name="LF_coxa" axis="0 0 1" range="-0.9 0.9"/>
      <geom name="LF_coxa" class="link" fromto="0 0 0 0.03 0 0" mass="0.045"/>
      <body name="LF_femur" pos="0.03 0 0">
        <joint name="LF_femur" axis="0 -1 0" range="-1.2 1.5"/>
        <geom name="LF_femur" class="link" fromto="0 0 0 0.07 0 0" mass="0.07"/>
        <body name="LF_tibia" pos="0.07 0 0">
          <joint name="LF_tibia" axis="0 -1 0" range="-2.7 -0.3"/>
          <geom name="LF_tibia" class="link" fromto="0 0 0 0.082 0 0" mass="0.055"/>
          <geom name="LF_foot" class="foot" pos="0.09 0 0" mass="0.005"/>
          <site name="foot_LF" pos="0.09 0 0" size="0.004"/>
        </body>
      </body>
    </body>
    <body name="LM_coxa" pos="0 0.06 0" euler="0 0 1.5707963268">
      <joint name="LM_coxa" axis="0 0 1" range="-0.9 0.9"/>
      <geom name="LM_coxa" class="link" fromto="0 0 0 0.03 0 0" mass="0.045"/>
      <body name="LM_femur" pos="0.03 0 0">
        <joint name="LM_femur" axis="0 -1 0" range="-1.2 1.5"/>
        <geom name="LM_femur" class="link" fromto="0 0 0 0.07 0 0" mass="0.07"/>
        <body name="LM_tibia" pos="0.07 0 0">
          <joint name="LM_tibia" axis="0 -1 0" range="-2.7 -0.3"/>
          <geom name="LM_tibia" class="link" fromto="0 0 0 0.082 0 0" mass="0.055"/>
          <geom name="LM_foot" class="foot" pos="0.09 0 0" mass="0.005"/>
          <site name="foot_LM" pos="0.09 0 0" size="0.004"/>
        </body>
      </body>
    </body>
    <body name="LR_coxa" pos="-0.09 0.05 0" euler="0 0 2.0831857871">
      <joint name="LR_coxa" axis="0 0 1" range="-0.9 0.9"/>
      <geom name="LR_coxa" class="link" fromto="0 0 0 0.03 0 0" mass="0.045"/>
      <body name="LR_femur" pos="0.03 0 0">
        <joint name="LR_femur" axis="0 -1 0" range="-1.2 1.5"/>
        <geom name="LR_femur" class="link" fromto="0 0 0 0.07 0 0" mass="0.07"/>
        <body name="LR_tibia" pos="0.07 0 0">
          <joint name="LR_tibia" axis="0 -1 0" range="-2.7 -0.3"/>
          <geom name="LR_tibia" class="link" fromto="0 0 0 0.082 0 0" mass="0.055"/>
          <geom name="LR_foot" class="foot" pos="0.09 0 0" mass="0.005"/>
          <site name="foot_LR" pos="0.09 0 0" size="0.004"/>
        </body>
      </body>
    </body>
    <body name="RF_coxa" pos="0.09 -0.05 0" euler="0 0 -1.0584068665">
      <joint name="RF_coxa" axis="0 0 1" range="-0.9 0.9"/>
      <geom name="RF_coxa" class="link" fromto="0 0 0 0.03 0 0" mass="0.045"/>
      <body name="RF_femur" pos="0.03 0 0">
        <joint name="RF_femur" axis="0 -1 0" range="-1.2 1.5"/>
        <geom name="RF_femur" class="link" fromto="0 0 0 0.07 0 0" mass="0.07"/>
        <body name="RF_tibia" pos="0.07 0 0">
          <joint name="RF_tibia" axis="0 -1 0" range="-2.7 -0.3"/>
          <geom name="RF_tibia" class="link" fromto="0 0 0 0.082 0 0" mass="0.055"/>
          <geom name="RF_foot" class="foot" pos="0.09 0 0" mass="0.005"/>
          <site name="foot_RF" pos="0.09 0 0" size="0.004"/>
        </body>
      </body>
    </body>
    <body name="RM_coxa" pos="0 -0.06 0" euler="0 0 -1.5707963268">
      <joint name="RM_coxa" axis="0 0 1" range="-0.9 0.9"/>
      <geom name="RM_coxa" class="link" fromto="0 0 0 0.03 0 0" mass="0.045"/>
      <body name="RM_femur" pos="0.03 0 0">
        <joint name="RM_femur" axis="0 -1 0" range="-1.2 1.5"/>
        <geom name="RM_femur" class="link" fromto="0 0 0 0.07 0 0" mass="0.07"/>
        <body name="RM_tibia" pos="0.07 0 0">
          <joint name="RM_tibia" axis="0 -1 0" range="-2.7 -0.3"/>
          <geom name="RM_tibia" class="link" fromto="0 0 0 0.082 0 0" mass="0.055"/>
          <geom name="RM_foot" class="foot" pos="0.09 0 0" mass="0.005"/>
          <site name="foot_RM" pos="0.09 0 0" size="0.004"/>
        </body>
      </body>
    </body>
    <body name="RR_coxa" pos="-0.09 -0.05 0" euler="0 0 -2.0831857871">
      <joint name="RR_coxa" axis="0 0 1" range="-0.9 0.9"/>
      <geom name="RR_coxa" class="link" fromto="0 0 0 0.03 0 0" mass="0.045"/>
      <body name="RR_femur" pos="0.03 0 0">
        <joint name="RR_femur" axis="0 -1 0" range="-1.2 1.5"/>
        <geom name="RR_femur" class="link" fromto="0 0 0 0.07 0 0" mass="0.07"/>
        <body name="RR_tibia" pos="0.07 0 0">
          <joint name="RR_tibia" axis="0 -1 0" range="-2.7 -0.3"/>
          <geom name="RR_tibia" class="link" fromto="0 0 0 0.082 0 0" mass="0.055"/>
          <geom name="RR_foot" class="foot" pos="0.09 0 0" mass="0.005"/>
          <site name="foot_RR" pos="0.09 0 0" size="0.004"/>
        </body>
      </body>
    </body>
    </body>
  </worldbody>
  <actuator>
    <position name="LF_coxa" joint="LF_coxa" ctrlrange="-0.9 0.9"/>
    <position name="LF_femur" joint="LF_femur" ctrlrange="-1.2 1.5"/>
    <position name="LF_tibia" joint="LF_tibia" ctrlrange="-2.7 -0.3"/>
    <position name="LM_coxa" joint="LM_coxa" ctrlrange="-0.9 0.9"/>
    <position name="LM_femur" joint="LM_femur" ctrlrange="-1.2 1.5"/>
    <position name="LM_tibia" joint="LM_tibia" ctrlrange="-2.7 -0.3"/>
    <position name="LR_coxa" joint="LR_coxa" ctrlrange="-0.9 0.9"/>
    <position name="LR_femur" joint="LR_femur" ctrlrange="-1.2 1.5"/>
    <position name="LR_tibia" joint="LR_tibia" ctrlrange="-2.7 -0.3"/>
    <position name="RF_coxa" joint="RF_coxa" ctrlrange="-0.9 0.9"/>
    <position name="RF_femur" joint="RF_femur" ctrlrange="-1.2 1.5"/>
    <position name="RF_tibia" joint="RF_tibia" ctrlrange="-2.7 -0.3"/>
    <position name="RM_coxa" joint="RM_coxa" ctrlrange="-0.9 0.9"/>
    <position name="RM_femur" joint="RM_femur" ctrlrange="-1.2 1.5"/>
    <position name="RM_tibia" joint="RM_tibia" ctrlrange="-2.7 -0.3"/>
    <position name="RR_coxa" joint="RR_coxa" ctrlrange="-0.9 0.9"/>
    <position name="RR_femur" joint="RR_femur" ctrlrange="-1.2 1.5"/>
    <position name="RR_tibia" joint="RR_tibia" ctrlrange="-2.7 -0.3"/>
  </actuator>
  <sensor>
    <framequat name="trunk_quat" objtype="site" objname="imu"/>
    <gyro name="trunk_gyro" site="imu"/>
    <accelerometer name="trunk_accel" site="imu"/>
    <framepos name="foot_LF" objtype="site" objname="foot_LF"/>
    <framepos name="foot_LM" objtype="site" objname="foot_LM"/>
    <framepos name="foot_LR" objtype="site" objname="foot_LR"/>
    <framepos name="foot_RF" objtype="site" objname="foot_RF"/>
    <framepos name="foot_RM" objtype="site" objname="foot_RM"/>
    <framepos name="foot_RR" objtype="site" objname="foot_RR"/>
  </sensor>
  <keyframe>
    <key name="stand" qpos="0 0 0.06 1 0 0 0 0.00000000 0.57300270 -2.11081052 0.00000000 0.56604004 -2.23792171 0.00000000 0.57300270 -2.11081052 0.00000000 0.57300270 -2.11081052 0.00000000 0.56604004 -2.23792171 0.00000000 0.57300270 -2.11081052" ctrl="0.00000000 0.57300270 -2.11081052 0.00000000 0.56604004 -2.23792171 0.00000000 0.57300270 -2.11081052 0.00000000 0.57300270 -2.11081052 0.00000000 0.56604004 -2.23792171 0.00000000 0.57300270 -2.11081052"/>
  </keyframe>
</mujoco>
