<!--
  TRIAGE lift-cube scene: a Franka Emika Panda lifting a 4 x 4 x 6 cm cube (after Isaac-Lift-Cube-Franka-v0).
  Written for this project. Numbers and where they come from:
  - link offsets, joint axes and ranges, link masses, centres of mass and inertia tensors: the
    Panda's published kinematic and inertial parameters (Franka Emika datasheet values, as also
    collected in MuJoCo Menagerie's franka_emika_panda model);
  - drives: Isaac Lab's lift task (FRANKA_PANDA_CFG) uses implicit joint PD with stiffness 80 and
    damping 4 on all arm joints, effort limits 87 N m (joints 1-4) and 12 N m (joints 5-7), and the
    fingers with stiffness 2e3, damping 1e2, effort 200 N, under gravity. This model uses the arm's
    soft drives (not Menagerie's kp 1000/750/300 position servos): with them a heavier cube really
    changes the arm's motion, which the epistemic estimator is meant to detect;
  - the gripper's drive: stiffness 1e3, damping 30, effort 200 N, between Isaac's 2e3/1e2 and
    Menagerie's 350/10. The fingers are coupled by a soft equality, not a rack; at 2e3 the driven
    finger stalls on an off-centre cube while the coupled one closes through it and shoves the cube
    out (the scripted expert lifted 88% of cubes grasped 9 mm off centre along the pads, 65% at
    12 mm), and at 350 the grip (7 N a finger) cannot hold a cube of 5x its mass (16%). At 1e3: 100%
    at 9 mm, 98% at 12 mm, 98% at 10x the mass (128 episodes each, mujoco);
  - joint damping 0.1 and armature 0.1 keep the explicit PD stable at 5 ms (Isaac's joints have none);
  - solver options: timestep 5 ms, implicitfast, 20 iterations, 8 line-search iterations. At 5
    iterations MuJoCo's C solver stops short on a slippery grasp (cube friction x0.2): it threw
    43% of the cubes and lifted 60% of the rest, where MuJoCo Warp lifted 96%; at 20 it lifts
    96.4% too, and more iterations change nothing (experiments/results/physics/solver-iterations-cpu.md);
  - the cube has priority 1 so that its friction (not the max with the finger pads) governs its
    contacts: a friction shift of the cube geom then really changes the grasp.
-->
<mujoco model="triage_panda_lift">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.005" iterations="20" ls_iterations="8" integrator="implicitfast">
    <flag eulerdamp="disable"/>
  </option>
  <!-- userdata: the arm's base targets of the "integral" action mode (task.action_to_ctrl) -->
  <size nuserdata="7"/>
  <custom>
    <numeric data="12" name="max_contact_points"/>
  </custom>

  <default>
    <default class="arm">
      <joint armature="0.1" damping="0.1" axis="0 0 1" range="-2.8973 2.8973"/>
      <position kp="80" kv="4" forcerange="-87 87"/>
      <default class="wrist">
        <position kp="80" kv="4" forcerange="-12 12"/>
      </default>
      <default class="finger">
        <joint axis="0 1 0" type="slide" range="0 0.04" armature="0.01" damping="0.1"/>
      </default>
      <default class="pad">
        <geom type="box" condim="3" solimp="0.99 0.995 0.01" solref="0.01 1" friction="1 0.005 0.0001"
              contype="1" conaffinity="1" rgba="0.2 0.2 0.2 1"/>
      </default>
    </default>
  </default>

  <worldbody>
    <light pos="0 0 1.5" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="0 0 0.05" contype="1" conaffinity="1" rgba="0.8 0.8 0.8 1"/>

    <body name="link0" childclass="arm">
      <inertial mass="0.629769" pos="-0.041018 -0.00014 0.049974" fullinertia="0.00315 0.00388 0.004285 8.2904e-7 0.00015 8.2299e-6"/>
      <body name="link1" pos="0 0 0.333">
        <inertial mass="4.970684" pos="0.003875 0.002081 -0.04762" fullinertia="0.70337 0.70661 0.0091170 -0.00013900 0.0067720 0.019169"/>
        <joint name="joint1"/>
        <body name="link2" quat="1 -1 0 0">
          <inertial mass="0.646926" pos="-0.003141 -0.02872 0.003495" fullinertia="0.0079620 2.8110e-2 2.5995e-2 -3.925e-3 1.0254e-2 7.04e-4"/>
          <joint name="joint2" range="-1.7628 1.7628"/>
          <body name="link3" pos="0 -0.316 0" quat="1 1 0 0">
            <inertial mass="3.228604" pos="2.7518e-2 3.9252e-2 -6.6502e-2" fullinertia="3.7242e-2 3.6155e-2 1.083e-2 -4.761e-3 -1.1396e-2 -1.2805e-2"/>
            <joint name="joint3"/>
            <body name="link4" pos="0.0825 0 0" quat="1 1 0 0">
              <inertial mass="3.587895" pos="-5.317e-2 1.04419e-1 2.7454e-2" fullinertia="2.5853e-2 1.9552e-2 2.8323e-2 7.796e-3 -1.332e-3 8.641e-3"/>
              <joint name="joint4" range="-3.0718 -0.0698"/>
              <body name="link5" pos="-0.0825 0.384 0" quat="1 -1 0 0">
                <inertial mass="1.225946" pos="-1.1953e-2 4.1065e-2 -3.8437e-2" fullinertia="3.5549e-2 2.9474e-2 8.627e-3 -2.117e-3 -4.037e-3 2.29e-4"/>
                <joint name="joint5"/>
                <body name="link6" quat="1 1 0 0">
                  <inertial mass="1.666555" pos="6.0149e-2 -1.4117e-2 -1.0517e-2" fullinertia="1.964e-3 4.354e-3 5.433e-3 1.09e-4 -1.158e-3 3.41e-4"/>
                  <joint name="joint6" range="-0.0175 3.7525"/>
                  <body name="link7" pos="0.088 0 0" quat="1 1 0 0">
                    <inertial mass="7.35522e-01" pos="1.0517e-2 -4.252e-3 6.1597e-2" fullinertia="1.2516e-2 1.0027e-2 4.815e-3 -4.28e-4 -1.196e-3 -7.41e-4"/>
                    <joint name="joint7"/>
                    <body name="hand" pos="0 0 0.107" quat="0.9238795 0 0 -0.3826834">
                      <inertial mass="0.73" pos="-0.01 0 0.03" diaginertia="0.001 0.0025 0.0017"/>
                      <geom name="hand_capsule" type="capsule" size="0.04 0.06" quat="1 1 0 0" pos="0 0 0.03"
                            contype="1" conaffinity="1" rgba="0.9 0.9 0.9 1"/>
                      <site name="grasp" pos="0 0 0.1034" size="0.005"/>
                      <body name="left_finger" pos="0 0 0.0584">
                        <inertial mass="0.015" pos="0 0 0" diaginertia="2.375e-6 2.375e-6 7.5e-7"/>
                        <joint name="finger_joint1" class="finger"/>
                        <geom class="pad" size="0.011 0.0075 0.01" pos="0 0.0185 0.011"/>
                        <geom name="left_pad" class="pad" size="0.00875 0.0076 0.00825" pos="0 0.00758 0.04525"/>
                      </body>
                      <body name="right_finger" pos="0 0 0.0584" quat="0 0 0 1">
                        <inertial mass="0.015" pos="0 0 0" diaginertia="2.375e-6 2.375e-6 7.5e-7"/>
                        <joint name="finger_joint2" class="finger"/>
                        <geom class="pad" size="0.011 0.0075 0.01" pos="0 0.0185 0.011"/>
                        <geom name="right_pad" class="pad" size="0.00875 0.0076 0.00825" pos="0 0.00758 0.04525"/>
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

    <body name="cube" pos="0.5 0 0.03">
      <freejoint name="cube_free"/>
      <geom name="cube" type="box" size="0.02 0.02 0.03" mass="0.1" condim="3" priority="1"
            friction="1 0.03 0.003" solref="0.01 1" contype="1" conaffinity="1" rgba="0 0.7 0.2 1"/>
      <site name="cube_center" size="0.005"/>
    </body>
  </worldbody>

  <contact>
    <exclude body1="hand" body2="left_finger"/>
    <exclude body1="hand" body2="right_finger"/>
    <exclude body1="left_finger" body2="right_finger"/>
    <exclude body1="link0" body2="link1"/>
  </contact>

  <equality>
    <joint joint1="finger_joint1" joint2="finger_joint2" solimp="0.95 0.99 0.001" solref="0.005 1"/>
  </equality>

  <actuator>
    <position name="a1" joint="joint1" class="arm" ctrlrange="-2.8973 2.8973"/>
    <position name="a2" joint="joint2" class="arm" ctrlrange="-1.7628 1.7628"/>
    <position name="a3" joint="joint3" class="arm" ctrlrange="-2.8973 2.8973"/>
    <position name="a4" joint="joint4" class="arm" ctrlrange="-3.0718 -0.0698"/>
    <position name="a5" joint="joint5" class="wrist" ctrlrange="-2.8973 2.8973"/>
    <position name="a6" joint="joint6" class="wrist" ctrlrange="-0.0175 3.7525"/>
    <position name="a7" joint="joint7" class="wrist" ctrlrange="-2.8973 2.8973"/>
    <position name="gripper" joint="finger_joint1" kp="1000" kv="30" forcerange="-200 200" ctrlrange="0 0.04"/>
  </actuator>

  <keyframe>
    <key name="default"
         qpos="0 -0.569 0 -2.810 0 3.037 0.741 0.04 0.04 0.5 0 0.03 1 0 0 0"
         ctrl="0 -0.569 0 -2.810 0 3.037 0.741 0.04"/>
  </keyframe>
</mujoco>
