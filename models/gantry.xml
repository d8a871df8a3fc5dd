<!--
  The electrolocation robot's XY gantry (paper section V-A, Fig. 4): a frame bridging the
  tank, an X slide, a Y slide carried by the X slide, and the carriage (a translucent
  breadboard) holding the four electrodes in their glass pipettes.

  Frame: the tank frame (origin at the water surface above the tank centre, z up). The joint
  positions are the carriage centre's x and y [m]; qpos = 0 puts the electrode cross over the
  tank centre. The electrode tips are the sites emitter_pos, emitter_neg, sensor_a, sensor_b;
  twin.mjcf moves them to the scene's electrode spacing and depth.

  Drive (section V-A: "two orthogonal linear slides that are driven by DC motors", "PID position
  controller"): each slide is a brushed DC motor coupled directly to an 8 mm-lead screw, held by
  MuJoCo's dcmotor actuator with its on-board PID (input="pos"). The transmission is the
  actuator gear: motor angle = 2 pi / lead * slide position = 785.398 rad/m, so the control and
  the actuator length are in motor radians (twin.sim converts).

  Nothing here collides: the twin has contacts off (nothing touches in the rig's use), so all
  geoms are visual. Masses are given by explicit inertials, with their sources.
-->
<mujoco model="gantry">
  <compiler angle="radian" autolimits="true"/>

  <!-- 2 ms: the slide loops ring at about 108 rad/s (58 ms period, 29 steps); a 10 mm step
       settles within 4 ms and 0.001 mm of the 1 ms result. Sleep on: the static scene (tank,
       objects) is computed once, not at every step; the actuated carriage never sleeps. -->
  <option timestep="0.002" integrator="implicitfast">
    <flag contact="disable" sleep="enable"/>
  </option>

  <default>
    <default class="gantry">
      <geom contype="0" conaffinity="0" density="0"/>
      <default class="visual">
        <geom group="2" type="box"/>
        <default class="pipette">
          <geom type="cylinder" material="glass" size="0.00025"/>
        </default>
        <default class="wire">
          <geom type="cylinder" material="silver" size="0.00019"/>
        </default>
      </default>
      <default class="slide">
        <!-- Travel +/-250 mm covers the +/-200 mm the twin needs (six-cylinder map image sweeps
             +/-180 mm) and keeps the pipettes 90 mm clear of the 375 mm tank walls. Damping:
             viscous drag of the linear guide and the screw's grease, our estimate (2 N s/m).
             Frictionloss: nut and guide Coulomb friction, 1.5 N, our estimate for a
             lubricated plastic anti-backlash nut (about 2 mN m of drag torque at the motor). -->
        <joint type="slide" range="-0.25 0.25" damping="2" frictionloss="1.5"/>
      </default>
      <default class="motor">
        <!-- A small brushed DC motor of the 20 W, 25 mm class, 24 V winding (figures rounded from
             the maxon RE 25 catalogue page, graphite brushes, 24 V: torque constant ~23.5 mN m/A,
             terminal resistance ~2.1 Ohm, terminal inductance ~0.24 mH, rotor inertia
             ~10.5 g cm^2), driven from a 24 V supply (Vmax).
             gear: 8 mm lead screw (e.g. Tr8x8, 4 starts), 2 pi / 0.008 = 785.398 rad/m.
             armature: rotor 1.05e-6 plus screw 1.6e-6 kg m^2 (steel, 8 mm x 500 mm:
             m r^2 / 2 = 0.197 kg * (4 mm)^2 / 2) = 2.65e-6 kg m^2 at the motor shaft.
             controller = "kp ki kd slewmax Imax Vmax" in motor torque space [N m/rad, N m/(rad s),
             N m s/rad, rad/s, rad s, V], our tuning: a 10 mm step settles to 0.1 mm in about
             0.22 s with about 0.03 mm overshoot (tests/twin/test_actuation.py); slewmax
             (0.25 m/s at the carriage, 196 rad/s) ramps large moves as a trajectory generator
             would; the integrator removes the friction's steady-state error, and Imax (enough
             to hold 1.5x the frictionloss) bounds it against wind-up and overshoot. -->
        <dcmotor gear="785.398" motorconst="0.0235" resistance="2.1" inductance="0.00024 0"
                 armature="2.65e-6" controller="0.08 0.3 0.003 196 0.01 24" input="pos"
                 ctrlrange="-196.35 196.35"/>
      </default>
      <site group="4" size="0.0005" rgba="1 0.2 0.2 1"/>
    </default>
  </default>

  <asset>
    <material name="aluminium" rgba="0.75 0.76 0.78 1" specular="0.6" shininess="0.6"/>
    <material name="black_anodised" rgba="0.12 0.12 0.13 1"/>
    <material name="breadboard" rgba="0.9 0.92 0.95 0.55"/>
    <material name="glass" rgba="0.85 0.95 1.0 0.45"/>
    <material name="silver" rgba="0.85 0.85 0.88 1" specular="0.9" shininess="0.9"/>
    <material name="motor_can" rgba="0.25 0.25 0.28 1"/>
  </asset>

  <worldbody>
    <body name="frame" childclass="gantry" pos="0 0 0">
      <!-- Two X rails on portal posts outside the tank, 200 mm above the water. -->
      <geom name="x_rail_pos" class="visual" material="aluminium" pos="0 0.45 0.2" size="0.45 0.02 0.02"/>
      <geom name="x_rail_neg" class="visual" material="aluminium" pos="0 -0.45 0.2" size="0.45 0.02 0.02"/>
      <geom name="post_pp" class="visual" material="black_anodised" pos="0.43 0.45 0.0" size="0.02 0.02 0.18"/>
      <geom name="post_pn" class="visual" material="black_anodised" pos="0.43 -0.45 0.0" size="0.02 0.02 0.18"/>
      <geom name="post_np" class="visual" material="black_anodised" pos="-0.43 0.45 0.0" size="0.02 0.02 0.18"/>
      <geom name="post_nn" class="visual" material="black_anodised" pos="-0.43 -0.45 0.0" size="0.02 0.02 0.18"/>
      <geom name="x_motor_can" class="visual" type="cylinder" material="motor_can" pos="-0.48 0.45 0.2"
            euler="0 1.5708 0" size="0.0125 0.03"/>
      <body name="x_slide" pos="0 0 0">
        <!-- Moving mass of the X axis: the Y beam, its rail, nut and the Y motor, about 2.0 kg
             (our estimate for a 1 m aluminium 40x40 extrusion, 1.5 kg/m, plus a 0.13 kg motor). -->
        <inertial pos="0 0 0.18" mass="2.0" diaginertia="0.17 0.001 0.17"/>
        <joint name="x" class="slide" axis="1 0 0"/>
        <geom name="y_beam" class="visual" material="aluminium" pos="0 0 0.18" size="0.02 0.47 0.02"/>
        <geom name="y_motor_can" class="visual" type="cylinder" material="motor_can" pos="0 -0.5 0.18"
              euler="1.5708 0 0" size="0.0125 0.03"/>
        <body name="y_slide" pos="0 0 0">
          <!-- Y carriage block, mast and breadboard with the electrodes, about 0.6 kg (our estimate). -->
          <inertial pos="0 0 0.1" mass="0.6" diaginertia="0.003 0.003 0.001"/>
          <joint name="y" class="slide" axis="0 1 0"/>
          <geom name="y_block" class="visual" material="black_anodised" pos="0 0 0.155" size="0.03 0.03 0.01"/>
          <geom name="mast" class="visual" material="aluminium" pos="0 0 0.1" size="0.01 0.01 0.045"/>
          <body name="carriage" pos="0 0 0.05">
            <!-- The breadboard, 50 mm above the water; sites at the electrode tips. Carried mass is
                 in y_slide's inertial. -->
            <geom name="breadboard" class="visual" material="breadboard" size="0.045 0.045 0.003"/>
            <site name="carriage_centre" pos="0 0 -0.05"/>
            <site name="emitter_pos" pos="0.0255 0 -0.1"/>
            <site name="emitter_neg" pos="-0.0255 0 -0.1"/>
            <site name="sensor_a" pos="0 0.0255 -0.1"/>
            <site name="sensor_b" pos="0 -0.0255 -0.1"/>
            <!-- Pipettes from the breadboard down to 2 mm above each tip, the bare wire below
                 (paper III-A: 0.38 mm silver wire in 0.5 mm glass pipettes). twin.mjcf refits them. -->
            <geom name="pipette_emitter_pos" class="pipette" fromto="0.0255 0 0 0.0255 0 -0.098"/>
            <geom name="pipette_emitter_neg" class="pipette" fromto="-0.0255 0 0 -0.0255 0 -0.098"/>
            <geom name="pipette_sensor_a" class="pipette" fromto="0 0.0255 0 0 0.0255 -0.098"/>
            <geom name="pipette_sensor_b" class="pipette" fromto="0 -0.0255 0 0 -0.0255 -0.098"/>
            <geom name="wire_emitter_pos" class="wire" fromto="0.0255 0 -0.098 0.0255 0 -0.1"/>
            <geom name="wire_emitter_neg" class="wire" fromto="-0.0255 0 -0.098 -0.0255 0 -0.1"/>
            <geom name="wire_sensor_a" class="wire" fromto="0 0.0255 -0.098 0 0.0255 -0.1"/>
            <geom name="wire_sensor_b" class="wire" fromto="0 -0.0255 -0.098 0 -0.0255 -0.1"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <dcmotor name="x_motor" class="motor" joint="x"/>
    <dcmotor name="y_motor" class="motor" joint="y"/>
  </actuator>

  <sensor>
    <!-- The field solver's differential signal dphi(sensor_a) - dphi(sensor_b) [V], noise free,
         before the amplifier; computed by twin.sim's mjcb_sensor dispatcher. -->
    <user name="field_signal" objtype="site" objname="carriage_centre" dim="1" needstage="pos"
          datatype="real"/>
    <!-- The same after the amplifier's gain and rails [V] (noise free). -->
    <user name="field_output" objtype="site" objname="carriage_centre" dim="1" needstage="pos"
          datatype="real"/>
    <jointpos name="x_pos" joint="x"/>
    <jointpos name="y_pos" joint="y"/>
  </sensor>

  <keyframe>
    <key name="home" qpos="0 0" ctrl="0 0"/>
  </keyframe>
</mujoco>
