<!-- humanoid3d: DeepMimic's humanoid character converted to MuJoCo by mjhumanoid.converter.
     Generated file: do not edit; run `python -m mjhumanoid.converter` to regenerate. -->
<mujoco model="humanoid3d">
  <compiler angle="radian" autolimits="true" />
  <option timestep="0.00416666667" integrator="Euler" gravity="0 0 -9.8" noslip_iterations="5">
    <flag island="disable" />
  </option>
  <default>
    <default class="humanoid3d">
      <joint armature="0" frictionloss="0" limited="false" />
      <geom friction="0.9 0.005 0.0001" rgba="0.4706 0.549 0.6863 1" />
      <default class="spherical">
        <joint type="ball" />
      </default>
      <default class="revolute">
        <joint type="hinge" limited="true" />
      </default>
      <default class="collision">
        <geom condim="3" group="0" />
      </default>
    </default>
  </default>
  <worldbody>
    <body name="root" pos="0 0 0.95" childclass="humanoid3d">
      <inertial pos="0 0 0.07" mass="6" diaginertia="0.01944 0.01944 0.01944" />
      <freejoint name="root" />
      <geom name="root" class="collision" pos="0 0 0.07" type="sphere" size="0.09" />
      <body name="chest" pos="0 0 0.236151">
        <inertial pos="0 0 0.12" mass="14" diaginertia="0.06776 0.06776 0.06776" />
        <joint name="chest" type="ball" class="spherical" />
        <geom name="chest" class="collision" pos="0 0 0.12" type="sphere" size="0.11" />
        <body name="neck" pos="0 0 0.223894">
          <inertial pos="0 0 0.175" mass="2" diaginertia="0.008405 0.008405 0.008405" />
          <joint name="neck" type="ball" class="spherical" />
          <geom name="neck" class="collision" pos="0 0 0.175" type="sphere" size="0.1025" />
        </body>
        <body name="right_shoulder" pos="-0.02405 -0.18311 0.2435">
          <inertial pos="0 0 -0.14" mass="1.5" diaginertia="0.010306 0.010306 0.002116" />
          <joint name="right_shoulder" type="ball" class="spherical" />
          <geom name="right_shoulder" class="collision" pos="0 0 -0.14" type="capsule" size="0.045 0.09" />
          <body name="right_elbow" pos="0 0 -0.274788">
            <inertial pos="0 0 -0.12" mass="1" diaginertia="0.00448441667 0.00448441667 0.00112066667" />
            <joint name="right_elbow" type="hinge" axis="0 -1 0" range="0 3.14" class="revolute" />
            <geom name="right_elbow" class="collision" pos="0 0 -0.12" type="capsule" size="0.04 0.0675" />
            <body name="right_wrist" pos="0 0 -0.258947">
              <inertial pos="0 0 0" mass="0.5" diaginertia="0.00032 0.00032 0.00032" />
              <geom name="right_wrist" class="collision" pos="0 0 0" type="sphere" size="0.04" />
            </body>
          </body>
        </body>
        <body name="left_shoulder" pos="-0.02405 0.18311 0.2435">
          <inertial pos="0 0 -0.14" mass="1.5" diaginertia="0.010306 0.010306 0.002116" />
          <joint name="left_shoulder" type="ball" class="spherical" />
          <geom name="left_shoulder" class="collision" pos="0 0 -0.14" type="capsule" size="0.045 0.09" />
          <body name="left_elbow" pos="0 0 -0.274788">
            <inertial pos="0 0 -0.12" mass="1" diaginertia="0.00448441667 0.00448441667 0.00112066667" />
            <joint name="left_elbow" type="hinge" axis="0 -1 0" range="0 3.14" class="revolute" />
            <geom name="left_elbow" class="collision" pos="0 0 -0.12" type="capsule" size="0.04 0.0675" />
            <body name="left_wrist" pos="0 0 -0.258947">
              <inertial pos="0 0 0" mass="0.5" diaginertia="0.00032 0.00032 0.00032" />
              <geom name="left_wrist" class="collision" pos="0 0 0" type="sphere" size="0.04" />
            </body>
          </body>
        </body>
      </body>
      <body name="right_hip" pos="0 -0.084887 0">
        <inertial pos="0 0 -0.21" mass="4.5" diaginertia="0.068358 0.068358 0.009408" />
        <joint name="right_hip" type="ball" class="spherical" />
        <geom name="right_hip" class="collision" pos="0 0 -0.21" type="capsule" size="0.055 0.15" />
        <body name="right_knee" pos="0 0 -0.421546">
          <inertial pos="0 0 -0.2" mass="3" diaginertia="0.045037 0.045037 0.005202" />
          <joint name="right_knee" type="hinge" axis="0 -1 0" range="-3.14 0" class="revolute" />
          <geom name="right_knee" class="collision" pos="0 0 -0.2" type="capsule" size="0.05 0.155" />
          <body name="right_ankle" pos="0 0 -0.40987">
            <inertial pos="0.045 0 -0.0225" mass="1" diaginertia="0.000927083333 0.00286283333 0.00328575" />
            <joint name="right_ankle" type="ball" class="spherical" />
            <geom name="right_ankle" class="collision" pos="0.045 0 -0.0225" type="box" size="0.0885 0.045 0.0275" />
          </body>
        </body>
      </body>
      <body name="left_hip" pos="0 0.084887 0">
        <inertial pos="0 0 -0.21" mass="4.5" diaginertia="0.068358 0.068358 0.009408" />
        <joint name="left_hip" type="ball" class="spherical" />
        <geom name="left_hip" class="collision" pos="0 0 -0.21" type="capsule" size="0.055 0.15" />
        <body name="left_knee" pos="0 0 -0.421546">
          <inertial pos="0 0 -0.2" mass="3" diaginertia="0.045037 0.045037 0.005202" />
          <joint name="left_knee" type="hinge" axis="0 -1 0" range="-3.14 0" class="revolute" />
          <geom name="left_knee" class="collision" pos="0 0 -0.2" type="capsule" size="0.05 0.155" />
          <body name="left_ankle" pos="0 0 -0.40987">
            <inertial pos="0.045 0 -0.0225" mass="1" diaginertia="0.000927083333 0.00286283333 0.00328575" />
            <joint name="left_ankle" type="ball" class="spherical" />
            <geom name="left_ankle" class="collision" pos="0.045 0 -0.0225" type="box" size="0.0885 0.045 0.0275" />
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="chest_x" joint="chest" gear="1 0 0 0 0 0" ctrlrange="-200 200" />
    <motor name="chest_y" joint="chest" gear="0 1 0 0 0 0" ctrlrange="-200 200" />
    <motor name="chest_z" joint="chest" gear="0 0 1 0 0 0" ctrlrange="-200 200" />
    <motor name="neck_x" joint="neck" gear="1 0 0 0 0 0" ctrlrange="-50 50" />
    <motor name="neck_y" joint="neck" gear="0 1 0 0 0 0" ctrlrange="-50 50" />
    <motor name="neck_z" joint="neck" gear="0 0 1 0 0 0" ctrlrange="-50 50" />
    <motor name="right_hip_x" joint="right_hip" gear="1 0 0 0 0 0" ctrlrange="-200 200" />
    <motor name="right_hip_y" joint="right_hip" gear="0 1 0 0 0 0" ctrlrange="-200 200" />
    <motor name="right_hip_z" joint="right_hip" gear="0 0 1 0 0 0" ctrlrange="-200 200" />
    <motor name="right_knee" joint="right_knee" ctrlrange="-150 150" />
    <motor name="right_ankle_x" joint="right_ankle" gear="1 0 0 0 0 0" ctrlrange="-90 90" />
    <motor name="right_ankle_y" joint="right_ankle" gear="0 1 0 0 0 0" ctrlrange="-90 90" />
    <motor name="right_ankle_z" joint="right_ankle" gear="0 0 1 0 0 0" ctrlrange="-90 90" />
    <motor name="right_shoulder_x" joint="right_shoulder" gear="1 0 0 0 0 0" ctrlrange="-100 100" />
    <motor name="right_shoulder_y" joint="right_shoulder" gear="0 1 0 0 0 0" ctrlrange="-100 100" />
    <motor name="right_shoulder_z" joint="right_shoulder" gear="0 0 1 0 0 0" ctrlrange="-100 100" />
    <motor name="right_elbow" joint="right_elbow" ctrlrange="-60 60" />
    <motor name="left_hip_x" joint="left_hip" gear="1 0 0 0 0 0" ctrlrange="-200 200" />
    <motor name="left_hip_y" joint="left_hip" gear="0 1 0 0 0 0" ctrlrange="-200 200" />
    <motor name="left_hip_z" joint="left_hip" gear="0 0 1 0 0 0" ctrlrange="-200 200" />
    <motor name="left_knee" joint="left_knee" ctrlrange="-150 150" />
    <motor name="left_ankle_x" joint="left_ankle" gear="1 0 0 0 0 0" ctrlrange="-90 90" />
    <motor name="left_ankle_y" joint="left_ankle" gear="0 1 0 0 0 0" ctrlrange="-90 90" />
    <motor name="left_ankle_z" joint="left_ankle" gear="0 0 1 0 0 0" ctrlrange="-90 90" />
    <motor name="left_shoulder_x" joint="left_shoulder" gear="1 0 0 0 0 0" ctrlrange="-100 100" />
    <motor name="left_shoulder_y" joint="left_shoulder" gear="0 1 0 0 0 0" ctrlrange="-100 100" />
    <motor name="left_shoulder_z" joint="left_shoulder" gear="0 0 1 0 0 0" ctrlrange="-100 100" />
    <motor name="left_elbow" joint="left_elbow" ctrlrange="-60 60" />
  </actuator>
  <custom>
    <text name="deepmimic_joints" data="root chest neck right_hip right_knee right_ankle right_shoulder right_elbow right_wrist left_hip left_knee left_ankle left_shoulder left_elbow left_wrist" />
    <numeric name="deepmimic_diff_weight" size="15" data="1 0.5 0.3 0.5 0.3 0.2 0.3 0.2 0 0.5 0.3 0.2 0.3 0.2 0" />
    <numeric name="deepmimic_end_effectors" size="4" data="5 8 11 14" />
    <numeric name="deepmimic_torque_limit" size="15" data="0 200 50 200 150 90 100 60 0 200 150 90 100 60 0" />
    <numeric name="deepmimic_kp" size="15" data="0 1000 100 500 500 400 400 300 0 500 500 400 400 300 0" />
    <numeric name="deepmimic_kd" size="15" data="0 100 10 50 50 40 40 30 0 50 50 40 40 30 0" />
  </custom>
  <contact>
    <exclude name="root_neck" body1="root" body2="neck" />
    <exclude name="root_right_knee" body1="root" body2="right_knee" />
    <exclude name="right_hip_right_ankle" body1="right_hip" body2="right_ankle" />
    <exclude name="root_right_ankle" body1="root" body2="right_ankle" />
    <exclude name="root_right_shoulder" body1="root" body2="right_shoulder" />
    <exclude name="chest_right_elbow" body1="chest" body2="right_elbow" />
    <exclude name="root_right_elbow" body1="root" body2="right_elbow" />
    <exclude name="right_shoulder_right_wrist" body1="right_shoulder" body2="right_wrist" />
    <exclude name="chest_right_wrist" body1="chest" body2="right_wrist" />
    <exclude name="root_right_wrist" body1="root" body2="right_wrist" />
    <exclude name="root_left_knee" body1="root" body2="left_knee" />
    <exclude name="left_hip_left_ankle" body1="left_hip" body2="left_ankle" />
    <exclude name="root_left_ankle" body1="root" body2="left_ankle" />
    <exclude name="root_left_shoulder" body1="root" body2="left_shoulder" />
    <exclude name="chest_left_elbow" body1="chest" body2="left_elbow" />
    <exclude name="root_left_elbow" body1="root" body2="left_elbow" />
    <exclude name="left_shoulder_left_wrist" body1="left_shoulder" body2="left_wrist" />
    <exclude name="chest_left_wrist" body1="chest" body2="left_wrist" />
    <exclude name="root_left_wrist" body1="root" body2="left_wrist" />
  </contact>
</mujoco>
