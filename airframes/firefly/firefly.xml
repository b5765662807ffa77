<?xml version="1.0"?>
<!--
  AscTec FireFly hexacopter (sfly-hil), JSBSim fdm_config, self-contained.
  Figures mirror airframes/firefly/__init__.py; tests/test_airframe.py checks them.

  Frames: locations are in the JSBSim structural frame (x aft, y right, z up),
  origin at the CG. BODY-frame directions of external forces and moments are
  body axes (x forward, y right, z down = FRD); a rotor pushes along -z.
  Thrust and torque magnitudes are signed, so a reversed rotor pulls down.

  Interface (all unitless or SI):
    fcs/esc-cmd-norm[i]     in   rotor command u in [-1, 1] (clipped), i = 0..5 = rotor 1..6
    fcs/rotor-fail[i]       in   0 healthy, 1 off (speed, thrust, torque zero at once),
                                 2 stuck (speed frozen at its current value)
    fcs/rotor-speed-norm[i] out  normalised rotor speed w, first-order lag of u, tau = 0.02 s
    fcs/rotor-thrust-n[i]   out  rotor thrust in N = 4.0 * w * |w| (negative = downward)
  Rotor reaction torque about body z (down) = spin * 0.016 m * thrust.
  Linear drag: 0.10 N/(m/s) along body x and y, 0.15 along body z, on air-relative velocity.
-->
<fdm_config name="firefly" version="2.0" release="BETA">
  <fileheader>
    <author>sfly-hil</author>
    <description>AscTec FireFly hexacopter, reversible rotors as external reactions</description>
  </fileheader>

  <metrics>
    <!-- Not used (no aerodynamic coefficients); JSBSim needs them to load. -->
    <wingarea unit="M2"> 0.1 </wingarea>
    <wingspan unit="M"> 0.6 </wingspan>
    <chord unit="M"> 0.2 </chord>
    <location name="AERORP" unit="M"> <x> 0 </x> <y> 0 </y> <z> 0 </z> </location>
    <location name="EYEPOINT" unit="M"> <x> 0 </x> <y> 0 </y> <z> 0 </z> </location>
    <location name="VRP" unit="M"> <x> 0 </x> <y> 0 </y> <z> 0 </z> </location>
  </metrics>

  <mass_balance>
    <!-- CG at the structural origin. Battery and payload sit at the CG, so the
         total inertia is the empty-frame inertia below (paper Table 2). -->
    <ixx unit="KG*M2"> 0.013 </ixx>
    <iyy unit="KG*M2"> 0.013 </iyy>
    <izz unit="KG*M2"> 0.021 </izz>
    <ixy unit="KG*M2"> 0 </ixy>
    <ixz unit="KG*M2"> 0 </ixz>
    <iyz unit="KG*M2"> 0 </iyz>
    <emptywt unit="KG"> 0.64 </emptywt>
    <location name="CG" unit="M"> <x> 0 </x> <y> 0 </y> <z> 0 </z> </location>
    <pointmass name="battery">
      <weight unit="KG"> 0.35 </weight>
      <location unit="M"> <x> 0 </x> <y> 0 </y> <z> 0 </z> </location>
    </pointmass>
    <pointmass name="payload">
      <weight unit="KG"> 0.1 </weight>
      <location unit="M"> <x> 0 </x> <y> 0 </y> <z> 0 </z> </location>
    </pointmass>
  </mass_balance>

  <ground_reactions>
    <!-- Four skid corners on a 0.15 m radius, 0.12 m below the CG plus the static
         spring deflection (0.267 mm at 1.09 kg), so the CG rests
         0.12 m above the ground. Close to critically damped (about 30 Hz);
         stable at dt <= 2 ms, oscillates at 4 ms.
         STRUCTURE contacts: the same friction in every direction (no rolling). -->
    <contact type="STRUCTURE" name="leg1">
      <location unit="M"> <x> -0.106066 </x> <y> 0.106066 </y> <z> -0.120267 </z> </location>
      <static_friction> 1.0 </static_friction>
      <dynamic_friction> 0.8 </dynamic_friction>
      <spring_coeff unit="N/M"> 10000.0 </spring_coeff>
      <damping_coeff unit="N/M/SEC"> 100.0 </damping_coeff>
    </contact>
    <contact type="STRUCTURE" name="leg2">
      <location unit="M"> <x> 0.106066 </x> <y> 0.106066 </y> <z> -0.120267 </z> </location>
      <static_friction> 1.0 </static_friction>
      <dynamic_friction> 0.8 </dynamic_friction>
      <spring_coeff unit="N/M"> 10000.0 </spring_coeff>
      <damping_coeff unit="N/M/SEC"> 100.0 </damping_coeff>
    </contact>
    <contact type="STRUCTURE" name="leg3">
      <location unit="M"> <x> 0.106066 </x> <y> -0.106066 </y> <z> -0.120267 </z> </location>
      <static_friction> 1.0 </static_friction>
      <dynamic_friction> 0.8 </dynamic_friction>
      <spring_coeff unit="N/M"> 10000.0 </spring_coeff>
      <damping_coeff unit="N/M/SEC"> 100.0 </damping_coeff>
    </contact>
    <contact type="STRUCTURE" name="leg4">
      <location unit="M"> <x> -0.106066 </x> <y> -0.106066 </y> <z> -0.120267 </z> </location>
      <static_friction> 1.0 </static_friction>
      <dynamic_friction> 0.8 </dynamic_friction>
      <spring_coeff unit="N/M"> 10000.0 </spring_coeff>
      <damping_coeff unit="N/M/SEC"> 100.0 </damping_coeff>
    </contact>
  </ground_reactions>

  <aerodynamics>
    <!-- No coefficients: drag is an external reaction below. The empty body axes
         only stop JSBSim choosing (and announcing) a default axis system. -->
    <axis name="X"/> <axis name="Y"/> <axis name="Z"/>
    <axis name="ROLL"/> <axis name="PITCH"/> <axis name="YAW"/>
  </aerodynamics>

  <system name="firefly-motors">
    <!-- Per rotor: clip u, failure flags, actuator = first-order lag 1/(tau s + 1)
         (JSBSim discretises it with Tustin at the dt set before loading), thrust.
         rotor-fail 1 zeroes the actuator input (fail_zero: its state decays, so a
         recovered rotor spins up from ~0) and forces the speed to 0 at once;
         rotor-fail 2 holds the actuator output (fail_stuck). -->
    <property value="0"> fcs/esc-cmd-norm[0] </property>
    <property value="0"> fcs/esc-cmd-norm[1] </property>
    <property value="0"> fcs/esc-cmd-norm[2] </property>
    <property value="0"> fcs/esc-cmd-norm[3] </property>
    <property value="0"> fcs/esc-cmd-norm[4] </property>
    <property value="0"> fcs/esc-cmd-norm[5] </property>
    <property value="0"> fcs/rotor-fail[0] </property>
    <property value="0"> fcs/rotor-fail[1] </property>
    <property value="0"> fcs/rotor-fail[2] </property>
    <property value="0"> fcs/rotor-fail[3] </property>
    <property value="0"> fcs/rotor-fail[4] </property>
    <property value="0"> fcs/rotor-fail[5] </property>

    <channel name="rotor1">
      <pure_gain name="rotor1-cmd">
        <input> fcs/esc-cmd-norm[0] </input>
        <gain> 1 </gain>
        <clipto> <min> -1 </min> <max> 1 </max> </clipto>
      </pure_gain>
      <switch name="rotor1-off">
        <default value="0"/>
        <test value="1"> fcs/rotor-fail[0] == 1 </test>
        <output> fcs/rotor1-motor/malfunction/fail_zero </output>
      </switch>
      <switch name="rotor1-stuck">
        <default value="0"/>
        <test value="1"> fcs/rotor-fail[0] == 2 </test>
        <output> fcs/rotor1-motor/malfunction/fail_stuck </output>
      </switch>
      <actuator name="rotor1-motor">
        <input> fcs/rotor1-cmd </input>
        <lag> 50.0 </lag>
      </actuator>
      <switch name="rotor1-speed">
        <default value="fcs/rotor1-motor"/>
        <test value="0"> fcs/rotor-fail[0] == 1 </test>
        <output> fcs/rotor-speed-norm[0] </output>
      </switch>
      <fcs_function name="rotor1-thrust">
        <function>
          <product>
            <value> 4.0 </value>
            <property> fcs/rotor-speed-norm[0] </property>
            <abs> <property> fcs/rotor-speed-norm[0] </property> </abs>
          </product>
        </function>
        <output> fcs/rotor-thrust-n[0] </output>
      </fcs_function>
    </channel>

    <channel name="rotor2">
      <pure_gain name="rotor2-cmd">
        <input> fcs/esc-cmd-norm[1] </input>
        <gain> 1 </gain>
        <clipto> <min> -1 </min> <max> 1 </max> </clipto>
      </pure_gain>
      <switch name="rotor2-off">
        <default value="0"/>
        <test value="1"> fcs/rotor-fail[1] == 1 </test>
        <output> fcs/rotor2-motor/malfunction/fail_zero </output>
      </switch>
      <switch name="rotor2-stuck">
        <default value="0"/>
        <test value="1"> fcs/rotor-fail[1] == 2 </test>
        <output> fcs/rotor2-motor/malfunction/fail_stuck </output>
      </switch>
      <actuator name="rotor2-motor">
        <input> fcs/rotor2-cmd </input>
        <lag> 50.0 </lag>
      </actuator>
      <switch name="rotor2-speed">
        <default value="fcs/rotor2-motor"/>
        <test value="0"> fcs/rotor-fail[1] == 1 </test>
        <output> fcs/rotor-speed-norm[1] </output>
      </switch>
      <fcs_function name="rotor2-thrust">
        <function>
          <product>
            <value> 4.0 </value>
            <property> fcs/rotor-speed-norm[1] </property>
            <abs> <property> fcs/rotor-speed-norm[1] </property> </abs>
          </product>
        </function>
        <output> fcs/rotor-thrust-n[1] </output>
      </fcs_function>
    </channel>

    <channel name="rotor3">
      <pure_gain name="rotor3-cmd">
        <input> fcs/esc-cmd-norm[2] </input>
        <gain> 1 </gain>
        <clipto> <min> -1 </min> <max> 1 </max> </clipto>
      </pure_gain>
      <switch name="rotor3-off">
        <default value="0"/>
        <test value="1"> fcs/rotor-fail[2] == 1 </test>
        <output> fcs/rotor3-motor/malfunction/fail_zero </output>
      </switch>
      <switch name="rotor3-stuck">
        <default value="0"/>
        <test value="1"> fcs/rotor-fail[2] == 2 </test>
        <output> fcs/rotor3-motor/malfunction/fail_stuck </output>
      </switch>
      <actuator name="rotor3-motor">
        <input> fcs/rotor3-cmd </input>
        <lag> 50.0 </lag>
      </actuator>
      <switch name="rotor3-speed">
        <default value="fcs/rotor3-motor"/>
        <test value="0"> fcs/rotor-fail[2] == 1 </test>
        <output> fcs/rotor-speed-norm[2] </output>
      </switch>
      <fcs_function name="rotor3-thrust">
        <function>
          <product>
            <value> 4.0 </value>
            <property> fcs/rotor-speed-norm[2] </property>
            <abs> <property> fcs/rotor-speed-norm[2] </property> </abs>
          </product>
        </function>
        <output> fcs/rotor-thrust-n[2] </output>
      </fcs_function>
    </channel>

    <channel name="rotor4">
      <pure_gain name="rotor4-cmd">
        <input> fcs/esc-cmd-norm[3] </input>
        <gain> 1 </gain>
        <clipto> <min> -1 </min> <max> 1 </max> </clipto>
      </pure_gain>
      <switch name="rotor4-off">
        <default value="0"/>
        <test value="1"> fcs/rotor-fail[3] == 1 </test>
        <output> fcs/rotor4-motor/malfunction/fail_zero </output>
      </switch>
      <switch name="rotor4-stuck">
        <default value="0"/>
        <test value="1"> fcs/rotor-fail[3] == 2 </test>
        <output> fcs/rotor4-motor/malfunction/fail_stuck </output>
      </switch>
      <actuator name="rotor4-motor">
        <input> fcs/rotor4-cmd </input>
        <lag> 50.0 </lag>
      </actuator>
      <switch name="rotor4-speed">
        <default value="fcs/rotor4-motor"/>
        <test value="0"> fcs/rotor-fail[3] == 1 </test>
        <output> fcs/rotor-speed-norm[3] </output>
      </switch>
      <fcs_function name="rotor4-thrust">
        <function>
          <product>
            <value> 4.0 </value>
            <property> fcs/rotor-speed-norm[3] </property>
            <abs> <property> fcs/rotor-speed-norm[3] </property> </abs>
          </product>
        </function>
        <output> fcs/rotor-thrust-n[3] </output>
      </fcs_function>
    </channel>

    <channel name="rotor5">
      <pure_gain name="rotor5-cmd">
        <input> fcs/esc-cmd-norm[4] </input>
        <gain> 1 </gain>
        <clipto> <min> -1 </min> <max> 1 </max> </clipto>
      </pure_gain>
      <switch name="rotor5-off">
        <default value="0"/>
        <test value="1"> fcs/rotor-fail[4] == 1 </test>
        <output> fcs/rotor5-motor/malfunction/fail_zero </output>
      </switch>
      <switch name="rotor5-stuck">
        <default value="0"/>
        <test value="1"> fcs/rotor-fail[4] == 2 </test>
        <output> fcs/rotor5-motor/malfunction/fail_stuck </output>
      </switch>
      <actuator name="rotor5-motor">
        <input> fcs/rotor5-cmd </input>
        <lag> 50.0 </lag>
      </actuator>
      <switch name="rotor5-speed">
        <default value="fcs/rotor5-motor"/>
        <test value="0"> fcs/rotor-fail[4] == 1 </test>
        <output> fcs/rotor-speed-norm[4] </output>
      </switch>
      <fcs_function name="rotor5-thrust">
        <function>
          <product>
            <value> 4.0 </value>
            <property> fcs/rotor-speed-norm[4] </property>
            <abs> <property> fcs/rotor-speed-norm[4] </property> </abs>
          </product>
        </function>
        <output> fcs/rotor-thrust-n[4] </output>
      </fcs_function>
    </channel>

    <channel name="rotor6">
      <pure_gain name="rotor6-cmd">
        <input> fcs/esc-cmd-norm[5] </input>
        <gain> 1 </gain>
        <clipto> <min> -1 </min> <max> 1 </max> </clipto>
      </pure_gain>
      <switch name="rotor6-off">
        <default value="0"/>
        <test value="1"> fcs/rotor-fail[5] == 1 </test>
        <output> fcs/rotor6-motor/malfunction/fail_zero </output>
      </switch>
      <switch name="rotor6-stuck">
        <default value="0"/>
        <test value="1"> fcs/rotor-fail[5] == 2 </test>
        <output> fcs/rotor6-motor/malfunction/fail_stuck </output>
      </switch>
      <actuator name="rotor6-motor">
        <input> fcs/rotor6-cmd </input>
        <lag> 50.0 </lag>
      </actuator>
      <switch name="rotor6-speed">
        <default value="fcs/rotor6-motor"/>
        <test value="0"> fcs/rotor-fail[5] == 1 </test>
        <output> fcs/rotor-speed-norm[5] </output>
      </switch>
      <fcs_function name="rotor6-thrust">
        <function>
          <product>
            <value> 4.0 </value>
            <property> fcs/rotor-speed-norm[5] </property>
            <abs> <property> fcs/rotor-speed-norm[5] </property> </abs>
          </product>
        </function>
        <output> fcs/rotor-thrust-n[5] </output>
      </fcs_function>
    </channel>
  </system>

  <external_reactions>
    <!-- rotor 1: azimuth 30 deg, spin +1; N -> lbf, N m -> lbf ft -->
    <force name="rotor1" frame="BODY">
      <function> <product> <property> fcs/rotor-thrust-n[0] </property> <value> 0.224808943 </value> </product> </function>
      <location unit="M"> <x> -0.186195 </x> <y> 0.1075 </y> <z> 0.0 </z> </location>
      <direction> <x> 0 </x> <y> 0 </y> <z> -1 </z> </direction>
    </force>
    <moment name="rotor1-torque" frame="BODY">
      <function> <product> <property> fcs/rotor-thrust-n[0] </property> <value> 0.011800994 </value> </product> </function>
      <direction> <x> 0 </x> <y> 0 </y> <z> 1 </z> </direction>
    </moment>
    <!-- rotor 2: azimuth 90 deg, spin -1; N -> lbf, N m -> lbf ft -->
    <force name="rotor2" frame="BODY">
      <function> <product> <property> fcs/rotor-thrust-n[1] </property> <value> 0.224808943 </value> </product> </function>
      <location unit="M"> <x> 0.0 </x> <y> 0.215 </y> <z> 0.0 </z> </location>
      <direction> <x> 0 </x> <y> 0 </y> <z> -1 </z> </direction>
    </force>
    <moment name="rotor2-torque" frame="BODY">
      <function> <product> <property> fcs/rotor-thrust-n[1] </property> <value> -0.011800994 </value> </product> </function>
      <direction> <x> 0 </x> <y> 0 </y> <z> 1 </z> </direction>
    </moment>
    <!-- rotor 3: azimuth 150 deg, spin +1; N -> lbf, N m -> lbf ft -->
    <force name="rotor3" frame="BODY">
      <function> <product> <property> fcs/rotor-thrust-n[2] </property> <value> 0.224808943 </value> </product> </function>
      <location unit="M"> <x> 0.186195 </x> <y> 0.1075 </y> <z> 0.0 </z> </location>
      <direction> <x> 0 </x> <y> 0 </y> <z> -1 </z> </direction>
    </force>
    <moment name="rotor3-torque" frame="BODY">
      <function> <product> <property> fcs/rotor-thrust-n[2] </property> <value> 0.011800994 </value> </product> </function>
      <direction> <x> 0 </x> <y> 0 </y> <z> 1 </z> </direction>
    </moment>
    <!-- rotor 4: azimuth 210 deg, spin -1; N -> lbf, N m -> lbf ft -->
    <force name="rotor4" frame="BODY">
      <function> <product> <property> fcs/rotor-thrust-n[3] </property> <value> 0.224808943 </value> </product> </function>
      <location unit="M"> <x> 0.186195 </x> <y> -0.1075 </y> <z> 0.0 </z> </location>
      <direction> <x> 0 </x> <y> 0 </y> <z> -1 </z> </direction>
    </force>
    <moment name="rotor4-torque" frame="BODY">
      <function> <product> <property> fcs/rotor-thrust-n[3] </property> <value> -0.011800994 </value> </product> </function>
      <direction> <x> 0 </x> <y> 0 </y> <z> 1 </z> </direction>
    </moment>
    <!-- rotor 5: azimuth 270 deg, spin +1; N -> lbf, N m -> lbf ft -->
    <force name="rotor5" frame="BODY">
      <function> <product> <property> fcs/rotor-thrust-n[4] </property> <value> 0.224808943 </value> </product> </function>
      <location unit="M"> <x> 0.0 </x> <y> -0.215 </y> <z> 0.0 </z> </location>
      <direction> <x> 0 </x> <y> 0 </y> <z> -1 </z> </direction>
    </force>
    <moment name="rotor5-torque" frame="BODY">
      <function> <product> <property> fcs/rotor-thrust-n[4] </property> <value> 0.011800994 </value> </product> </function>
      <direction> <x> 0 </x> <y> 0 </y> <z> 1 </z> </direction>
    </moment>
    <!-- rotor 6: azimuth 330 deg, spin -1; N -> lbf, N m -> lbf ft -->
    <force name="rotor6" frame="BODY">
      <function> <product> <property> fcs/rotor-thrust-n[5] </property> <value> 0.224808943 </value> </product> </function>
      <location unit="M"> <x> -0.186195 </x> <y> -0.1075 </y> <z> 0.0 </z> </location>
      <direction> <x> 0 </x> <y> 0 </y> <z> -1 </z> </direction>
    </force>
    <moment name="rotor6-torque" frame="BODY">
      <function> <product> <property> fcs/rotor-thrust-n[5] </property> <value> -0.011800994 </value> </product> </function>
      <direction> <x> 0 </x> <y> 0 </y> <z> 1 </z> </direction>
    </moment>
    <!-- Linear drag on the air-relative body velocity (N per m/s -> lbf per ft/s). -->
    <force name="drag-x" frame="BODY">
      <function> <product> <property> velocities/u-aero-fps </property> <value> -0.006852177 </value> </product> </function>
      <location unit="M"> <x> 0 </x> <y> 0 </y> <z> 0 </z> </location>
      <direction> <x> 1 </x> <y> 0 </y> <z> 0 </z> </direction>
    </force>
    <force name="drag-y" frame="BODY">
      <function> <product> <property> velocities/v-aero-fps </property> <value> -0.006852177 </value> </product> </function>
      <location unit="M"> <x> 0 </x> <y> 0 </y> <z> 0 </z> </location>
      <direction> <x> 0 </x> <y> 1 </y> <z> 0 </z> </direction>
    </force>
    <force name="drag-z" frame="BODY">
      <function> <product> <property> velocities/w-aero-fps </property> <value> -0.010278265 </value> </product> </function>
      <location unit="M"> <x> 0 </x> <y> 0 </y> <z> 0 </z> </location>
      <direction> <x> 0 </x> <y> 0 </y> <z> 1 </z> </direction>
    </force>
  </external_reactions>
</fdm_config>
