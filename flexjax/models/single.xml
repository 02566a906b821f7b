<mujoco model="single">
  <!-- flexjax built-in 'single': one vertical-axis joint carrying a link of 2 kg m^2 about the axis
       (the online experiment's joint). Gravity acts along the axis, so it exerts no joint torque. -->
  <compiler angle="radian" autolimits="true"/>
  <option gravity="0 0 -9.81"><flag contact="disable"/></option>
  <default><geom contype="0" conaffinity="0" rgba="0.2 0.5 0.85 1"/></default>
  <worldbody>
    <body name="link1" pos="0 0 0">
      <inertial pos="0 0 0" mass="10" diaginertia="1.0 1.0 2.0"/>
      <joint name="joint1" type="hinge" axis="0 0 1"/>
      <geom type="box" size="0.4 0.03 0.03" pos="0.4 0 0"/>
      <site name="tip" pos="0.8 0 0" size="0.01"/>
    </body>
  </worldbody>
</mujoco>
