<!--
  The project's quadrotor (docs/flight.md): 18-inch two-blade rotors whose shaft angles are
  MuJoCo hinge state.

  Where each number comes from
  ============================
  Geometry (dronesim/constants.py, from the base work Serussi et al. 2024 / EARS_code):
    hubs at (+-0.3429, +-0.3429) m, rotor order (+,+), (+,-), (-,+), (-,-); rotor radius
    0.2286 m (18 in diameter, D = 0.4572 m); spin s = (+1, -1, -1, +1) (+1 = CCW seen from
    above), so diagonal rotors turn the same way. The rotor plane is the body frame's z = 0.

  Aerodynamics (custom numerics below, read by dronesim/model.py):
    thrust T = C_T rho n^2 D^4 (n in rev/s), drag torque Q = C_Q rho n^2 D^5, C_Q = C_P / 2 pi.
    C_T = 0.10 and C_P = 0.04 are representative static coefficients of two-blade propellers
    of this size class in the UIUC propeller database (Brandt & Selig, "Propeller performance
    data at low Reynolds numbers", AIAA 2011-1255: static C_T ~ 0.08-0.15, C_P ~ 0.03-0.08).
    rho = 1.225 kg/m^3 (ISA sea level). In rad/s: k_T = C_T rho D^4 / (4 pi^2)
    = 1.35582e-4 N/(rad/s)^2, k_Q = C_Q rho D^5 / (4 pi^2) = 3.94628e-6 N m/(rad/s)^2.
    At the hover speed n = 23.4375 rev/s (Omega = 147.26 rad/s, fs / 512 samples per rev):
    T = 2.94025 N per rotor, Q = 0.0856 N m per rotor.

  Mass: chosen so that hover needs exactly 23.4375 rev/s on every rotor:
    m = 4 T / g = 4 * 2.9402451734923485 / 9.81 = 1.1988767272140055 kg (whole drone,
    rotors included). Rotors: 0.045 kg blade pair (typical 18-inch carbon two-blade prop)
    + 0.060 kg rotating outer bell of the motor = 0.105 kg each. Frame: 4 motor stators
    0.080 kg, 2 diagonal arms 0.070 kg, and the central hub (battery, electronics) takes the
    remainder 1.1988767272140055 - 4*0.105 - 4*0.080 - 2*0.070 = 0.31887672721400556 kg.

  Rotor inertia (MuJoCo computes it from the geoms): blade pair as a 0.4572 x 0.04 x 0.005 m
    box (I_zz = m (L^2 + w^2) / 12 = 7.90e-4 kg m^2), bell as a solid cylinder r = 0.04 m
    (I_zz = m r^2 / 2 = 4.8e-5 kg m^2): J = 8.38e-4 kg m^2 about the shaft.

  Motors (custom numerics; dronesim/motors.py): a large outrunner on a current-limited ESC.
    tau_max = 2.5 N m peak torque (current limit), DC-motor torque-speed line
    tau <= tau_stall (1 - omega / omega_noload) with tau_stall = 8 N m and
    omega_noload = 2 Omega = 294.52 rad/s (the speed limit), and a first-order lag
    tau_m = 1 ms between commanded and produced torque (winding L/R and ESC current loop),
    modelled by the actuator's filterexact dynamics; actearly so the lag is the only delay.

  Simulation: timestep 4 ms (48 audio samples): the phase loop's discrete feed-forward is
    exact at the steps, and the shaft angles resampled at fs match the commanded schedule to
    0.02 samples for "sines" (0.008 at 2 ms), at twice the speed. Contacts off (free air).
-->
<mujoco model="quadrotor">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.004" integrator="implicitfast" gravity="0 0 -9.81">
    <flag contact="disable"/>
  </option>

  <custom>
    <numeric name="rho" data="1.225"/>
    <numeric name="C_T" data="0.10"/>
    <numeric name="C_P" data="0.04"/>
    <numeric name="rotor_diameter" data="0.4572"/>
    <numeric name="tau_max" data="2.5"/>
    <numeric name="tau_stall" data="8.0"/>
    <numeric name="omega_noload" data="294.52431127900473"/>
    <numeric name="tau_m" data="0.001"/>
  </custom>

  <default>
    <geom contype="0" conaffinity="0" density="0"/>
    <default class="arm">
      <geom type="box" size="0.5 0.012 0.008" mass="0.070" rgba="0.2 0.2 0.2 1"/>
    </default>
    <default class="stator">
      <geom type="cylinder" size="0.035 0.02" mass="0.080" rgba="0.3 0.3 0.3 1"/>
    </default>
    <default class="blades">
      <geom type="box" size="0.2286 0.02 0.0025" mass="0.045" rgba="0.1 0.1 0.1 1"/>
    </default>
    <default class="bell">
      <geom type="cylinder" size="0.04 0.0075" pos="0 0 -0.01" mass="0.060" rgba="0.7 0.1 0.1 1"/>
    </default>
    <default class="motor">
      <general gainprm="1" dyntype="filterexact" dynprm="0.001" actearly="true"
               ctrlrange="-2.5 2.5"/>
    </default>
  </default>

  <worldbody>
    <light pos="0 0 5" dir="0 0 -1"/>
    <body name="drone" pos="0 0 1.5">
      <freejoint name="root"/>
      <geom name="hub" type="box" size="0.1 0.1 0.03" pos="0 0 -0.04" mass="0.31887672721400556"
            rgba="0.4 0.4 0.5 1"/>
      <geom class="arm" pos="0 0 -0.03" euler="0 0 0.7853981633974483"/>
      <geom class="arm" pos="0 0 -0.03" euler="0 0 -0.7853981633974483"/>
      <geom class="stator" pos="0.3429 0.3429 -0.03"/>
      <geom class="stator" pos="0.3429 -0.3429 -0.03"/>
      <geom class="stator" pos="-0.3429 0.3429 -0.03"/>
      <geom class="stator" pos="-0.3429 -0.3429 -0.03"/>
      <body name="rotor0" pos="0.3429 0.3429 0">
        <joint name="shaft0" type="hinge" axis="0 0 1"/>
        <geom class="blades"/>
        <geom class="bell"/>
      </body>
      <body name="rotor1" pos="0.3429 -0.3429 0">
        <joint name="shaft1" type="hinge" axis="0 0 1"/>
        <geom class="blades"/>
        <geom class="bell"/>
      </body>
      <body name="rotor2" pos="-0.3429 0.3429 0">
        <joint name="shaft2" type="hinge" axis="0 0 1"/>
        <geom class="blades"/>
        <geom class="bell"/>
      </body>
      <body name="rotor3" pos="-0.3429 -0.3429 0">
        <joint name="shaft3" type="hinge" axis="0 0 1"/>
        <geom class="blades"/>
        <geom class="bell"/>
      </body>
    </body>
  </worldbody>

  <actuator>
    <!-- ctrl = commanded shaft torque [N m] along the hinge axis (+z of the body). -->
    <general name="motor0" class="motor" joint="shaft0"/>
    <general name="motor1" class="motor" joint="shaft1"/>
    <general name="motor2" class="motor" joint="shaft2"/>
    <general name="motor3" class="motor" joint="shaft3"/>
  </actuator>
</mujoco>
