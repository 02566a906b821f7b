<mujoco model="lbr4">
  <!-- flexjax built-in 'lbr4': joints 1-4 of the LBR iiwa 14; wrist links 5-7 locked and lumped onto link 4 -->
  <!-- Kinematic and inertial figures of the KUKA LBR iiwa 14 (MuJoCo Menagerie kuka_iiwa_14,
       BSD-3). Every joint turns about its body's local z axis. Stiffness is a flexjax parameter,
       not an MJCF field. Contacts and limits are off: the model is for free-space dynamics. -->
  <compiler angle="radian" autolimits="true"/>
  <option gravity="0 0 -9.81"><flag contact="disable"/></option>
  <default><geom contype="0" conaffinity="0" rgba="0.85 0.5 0.1 1"/></default>
  <worldbody>
    <body name="base" pos="0 0 0">
      <inertial pos="-0.1 0 0.07" mass="5" diaginertia="0.05 0.06 0.03"/>
      <geom type="cylinder" size="0.06 0.04" pos="0 0 0.04"/>
      <body name="link1" pos="0 0 0.1575" quat="1 0 0 0">
        <inertial pos="0 -0.03 0.12" mass="5.76" diaginertia="0.0333 0.033 0.0123"/>
        <joint name="joint1" type="hinge" axis="0 0 1" range="-2.96706 2.96706"/>
        <geom type="capsule" fromto="0 0 0 0 -0.03 0.12" size="0.04"/>
        <body name="link2" pos="0 0 0.2025" quat="0 0 1 1">
          <inertial pos="0.0003 0.059 0.042" mass="6.35" diaginertia="0.0305 0.0304 0.011"/>
          <joint name="joint2" type="hinge" axis="0 0 1" range="-2.0944 2.0944"/>
          <geom type="capsule" fromto="0 0 0 0.0003 0.059 0.042" size="0.04"/>
          <body name="link3" pos="0 0.2045 0" quat="0 0 1 1">
            <inertial pos="0 0.03 0.13" mass="3.5" diaginertia="0.025 0.0238 0.0076"/>
            <joint name="joint3" type="hinge" axis="0 0 1" range="-2.96706 2.96706"/>
            <geom type="capsule" fromto="0 0 0 0 0.03 0.13" size="0.04"/>
            <body name="link4" pos="0 0 0.2155" quat="1 1 0 0">
              <inertial pos="0 0.067 0.034" mass="3.5" diaginertia="0.017 0.0164 0.006"/>
              <joint name="joint4" type="hinge" axis="0 0 1" range="-2.0944 2.0944"/>
              <geom type="capsule" fromto="0 0 0 0 0.067 0.034" size="0.04"/>
              <body name="link5" pos="0 0.1845 0" quat="0 0 1 1">
                <inertial pos="0.0001 0.021 0.076" mass="3.5" diaginertia="0.01 0.0087 0.00449"/>
                <!-- joint5 locked at 0: this body is welded to its parent -->
                <geom type="capsule" fromto="0 0 0 0.0001 0.021 0.076" size="0.04"/>
                <body name="link6" pos="0 0 0.2155" quat="1 1 0 0">
                  <inertial pos="0 0.0006 0.0004" mass="1.8" diaginertia="0.0049 0.0047 0.0036"/>
                  <!-- joint6 locked at 0: this body is welded to its parent -->
                  <geom type="capsule" fromto="0 0 0 0 0.0006 0.0004" size="0.04"/>
                  <body name="link7" pos="0 0.081 0" quat="0 0 1 1">
                    <inertial pos="0 0 0.02" mass="1.2" diaginertia="0.001 0.001 0.001"/>
                    <!-- joint7 locked at 0: this body is welded to its parent -->
                    <geom type="capsule" fromto="0 0 0 0 0 0.02" size="0.04"/>
                    <site name="tip" pos="0 0 0.045" size="0.01"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
