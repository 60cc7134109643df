<?xml version="1.0"?>
<!--
  dualtrack_quad: a 1.5 kg quadrotor (X, PX4's Gazebo "iris" class) for the dualtrack SITL.

  No JSBSim engines: the four rotors are external forces in the body frame whose magnitudes
  (external_reactions/rotorN/magnitude) sitl/dynamics_jsbsim.py writes every step from its motor model,
  and the rotors' drag torque is one external moment about body z
  (external_reactions/rotor-yaw/magnitude-lbsft). JSBSim reads those magnitudes in lbf and lbf*ft
  whatever the XML says, so the Python side converts from N and N*m; the units written here say so.

  Frames: locations are in JSBSim's structural frame (x AFT, y right, z UP), metres, origin at the CG.
  Directions of BODY-frame forces are in JSBSim's body frame (x forward, y right, z down = FRD).
  Rotor order and positions are PX4's quad X: 1 front-right, 2 rear-left, 3 front-left, 4 rear-right,
  on arms of 0.25 m (0.1768 m along x and y). Keep them in step with sitl/control.py's QuadXGeometry.
-->
<fdm_config name="dualtrack_quad" version="2.0" release="BETA">
  <fileheader>
    <author>dualtrack</author>
    <description>1.5 kg quadrotor, rotors as external forces driven by sitl/dynamics_jsbsim.py</description>
  </fileheader>

  <!-- JSBSim wants reference geometry; the drag below uses its own area, so these only need to be sane. -->
  <metrics>
    <wingarea unit="M2"> 0.1 </wingarea>
    <wingspan unit="M"> 0.5 </wingspan>
    <chord unit="M"> 0.2 </chord>
    <htailarea unit="M2"> 0.0 </htailarea>
    <htailarm unit="M"> 0.0 </htailarm>
    <vtailarea unit="M2"> 0.0 </vtailarea>
    <vtailarm unit="M"> 0.0 </vtailarm>
    <location name="AERORP" unit="M"> <x> 0.0 </x> <y> 0.0 </y> <z> 0.0 </z> </location>
    <location name="EYEPOINT" unit="M"> <x> 0.0 </x> <y> 0.0 </y> <z> 0.0 </z> </location>
    <location name="VRP" unit="M"> <x> 0.0 </x> <y> 0.0 </y> <z> 0.0 </z> </location>
  </metrics>

  <!-- Mass and inertia of PX4's Gazebo iris (1.5 kg). -->
  <mass_balance>
    <ixx unit="KG*M2"> 0.029125 </ixx>
    <iyy unit="KG*M2"> 0.029125 </iyy>
    <izz unit="KG*M2"> 0.055225 </izz>
    <ixy unit="KG*M2"> 0.0 </ixy>
    <ixz unit="KG*M2"> 0.0 </ixz>
    <iyz unit="KG*M2"> 0.0 </iyz>
    <emptywt unit="KG"> 1.5 </emptywt>
    <location name="CG" unit="M"> <x> 0.0 </x> <y> 0.0 </y> <z> 0.0 </z> </location>
  </mass_balance>

  <!-- Four legs 0.10 m below the CG, under the arms. Springs: ~4 mm static deflection at 1.5 kg,
       critically damped (zeta ~ 1), so a touchdown does not bounce. -->
  <ground_reactions>
    <contact type="BOGEY" name="LEG_FRONT_RIGHT">
      <location unit="M"> <x> -0.12 </x> <y> 0.12 </y> <z> -0.10 </z> </location>
      <static_friction> 0.9 </static_friction> <dynamic_friction> 0.6 </dynamic_friction>
      <rolling_friction> 0.6 </rolling_friction>
      <spring_coeff unit="LBS/FT"> 60.0 </spring_coeff> <damping_coeff unit="LBS/FT/SEC"> 2.5 </damping_coeff>
      <max_steer unit="DEG"> 0.0 </max_steer> <brake_group> NONE </brake_group> <retractable> 0 </retractable>
    </contact>
    <contact type="BOGEY" name="LEG_REAR_LEFT">
      <location unit="M"> <x> 0.12 </x> <y> -0.12 </y> <z> -0.10 </z> </location>
      <static_friction> 0.9 </static_friction> <dynamic_friction> 0.6 </dynamic_friction>
      <rolling_friction> 0.6 </rolling_friction>
      <spring_coeff unit="LBS/FT"> 60.0 </spring_coeff> <damping_coeff unit="LBS/FT/SEC"> 2.5 </damping_coeff>
      <max_steer unit="DEG"> 0.0 </max_steer> <brake_group> NONE </brake_group> <retractable> 0 </retractable>
    </contact>
    <contact type="BOGEY" name="LEG_FRONT_LEFT">
      <location unit="M"> <x> -0.12 </x> <y> -0.12 </y> <z> -0.10 </z> </location>
      <static_friction> 0.9 </static_friction> <dynamic_friction> 0.6 </dynamic_friction>
      <rolling_friction> 0.6 </rolling_friction>
      <spring_coeff unit="LBS/FT"> 60.0 </spring_coeff> <damping_coeff unit="LBS/FT/SEC"> 2.5 </damping_coeff>
      <max_steer unit="DEG"> 0.0 </max_steer> <brake_group> NONE </brake_group> <retractable> 0 </retractable>
    </contact>
    <contact type="BOGEY" name="LEG_REAR_RIGHT">
      <location unit="M"> <x> 0.12 </x> <y> 0.12 </y> <z> -0.10 </z> </location>
      <static_friction> 0.9 </static_friction> <dynamic_friction> 0.6 </dynamic_friction>
      <rolling_friction> 0.6 </rolling_friction>
      <spring_coeff unit="LBS/FT"> 60.0 </spring_coeff> <damping_coeff unit="LBS/FT/SEC"> 2.5 </damping_coeff>
      <max_steer unit="DEG"> 0.0 </max_steer> <brake_group> NONE </brake_group> <retractable> 0 </retractable>
    </contact>
  </ground_reactions>

  <!-- The rotors: thrust along body -z (up) at each rotor hub; magnitudes in lbf, set from Python. -->
  <external_reactions>
    <force name="rotor1" frame="BODY" unit="LBS">
      <location unit="M"> <x> -0.1768 </x> <y> 0.1768 </y> <z> 0.0 </z> </location>
      <direction> <x> 0.0 </x> <y> 0.0 </y> <z> -1.0 </z> </direction>
    </force>
    <force name="rotor2" frame="BODY" unit="LBS">
      <location unit="M"> <x> 0.1768 </x> <y> -0.1768 </y> <z> 0.0 </z> </location>
      <direction> <x> 0.0 </x> <y> 0.0 </y> <z> -1.0 </z> </direction>
    </force>
    <force name="rotor3" frame="BODY" unit="LBS">
      <location unit="M"> <x> -0.1768 </x> <y> -0.1768 </y> <z> 0.0 </z> </location>
      <direction> <x> 0.0 </x> <y> 0.0 </y> <z> -1.0 </z> </direction>
    </force>
    <force name="rotor4" frame="BODY" unit="LBS">
      <location unit="M"> <x> 0.1768 </x> <y> 0.1768 </y> <z> 0.0 </z> </location>
      <direction> <x> 0.0 </x> <y> 0.0 </y> <z> -1.0 </z> </direction>
    </force>
    <!-- The rotors' drag torque about body z (down): + turns the nose to the right. lbf*ft. -->
    <moment name="rotor-yaw" frame="BODY" unit="LBSFT">
      <direction> <x> 0.0 </x> <y> 0.0 </y> <z> 1.0 </z> </direction>
    </moment>
  </external_reactions>

  <!-- Quadratic drag of the air-relative velocity (wind and turbulence included), per body axis:
       F = -1/2 rho Cd*S u_aero |v_aero| with Cd*S = 0.1 m^2 = 1.0764 ft^2 (all in JSBSim's units:
       slug/ft^3 * ft/s * ft/s * ft^2 = lbf). The same drag area as sitl/dynamics_simple.py. -->
  <aerodynamics>
    <axis name="X">
      <function name="aero/force/drag_x_lbs">
        <product>
          <value> -0.53820 </value>  <!-- -1/2 * 1.0764 ft^2 -->
          <property> atmosphere/rho-slugs_ft3 </property>
          <property> velocities/u-aero-fps </property>
          <property> velocities/vt-fps </property>
        </product>
      </function>
    </axis>
    <axis name="Y">
      <function name="aero/force/drag_y_lbs">
        <product>
          <value> -0.53820 </value>
          <property> atmosphere/rho-slugs_ft3 </property>
          <property> velocities/v-aero-fps </property>
          <property> velocities/vt-fps </property>
        </product>
      </function>
    </axis>
    <axis name="Z">
      <function name="aero/force/drag_z_lbs">
        <product>
          <value> -0.53820 </value>
          <property> atmosphere/rho-slugs_ft3 </property>
          <property> velocities/w-aero-fps </property>
          <property> velocities/vt-fps </property>
        </product>
      </function>
    </axis>
  </aerodynamics>
</fdm_config>
