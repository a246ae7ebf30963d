# The paper's bound case 1 on a rig that measures the length only, with a realistic
# sensor: 10 um (std) of noise on x1, no velocity sensor.  The controller gives the law
# the state of a steady-state Kalman filter on the model (2) (docs/estimation.md).
# Everything else is paper_case1.yaml.  Offline:
# `pm_ilc_offline --scenario src/pm_description/config/paper_case1_length_sensor.yaml`.
# Units: SI (m, s, m/s), except u = P - P0 and its bounds, in kPa (the paper's).
/**:
  ros__parameters:
    scenario_name: paper_case1_length_sensor
    sample_rate: 1000.0
    nominal_pressure: 338536.0   # P0 (Pa); u = P - P0 is in kPa inside the law
    valve:                     # absolute pressure the valve can apply; commands are clipped
      min_pressure: 0.0
      max_pressure: 800000.0   # Pa (8 bar supply)
    constraints:
      position_limit: 0.02     # k_s1 (m): |x1| < 0.02
      velocity_limit: 0.15     # k_s2 (m/s): |x2| < 0.15
    trajectory:
      kind: sinusoid           # x1r = 0.015 sin(2 pi t), x2r = 0.03 pi cos(2 pi t)
      amplitude: 0.015
      offset: 0.0
      period: 1.0
      file: ''
    alignment:
      lead_in_duration: 1.0    # s; quintic to the orbit's slowest point, then the orbit to phase 0
      position_tolerance: 5.0e-5  # m: 5 sigma of the length noise: a first *measured* state
                                  # this close to x_r(0) is on the orbit (docs/estimation.md)
      velocity_tolerance: 1.0e-5  # m/s

pm_sim:
  ros__parameters:
    plant:
      model: benchmark         # normalized model (2) with Fig. 2's B(t), K(t)
      substeps: 1
      benchmark:
        damping_inflation_mean: 0.69
        damping_inflation_amplitude: 0.069
        damping_deflation_mean: 0.72
        damping_deflation_amplitude: 0.072
        stiffness_low_pressure_mean: 5.27
        stiffness_low_pressure_amplitude: 0.53
        stiffness_high_pressure_mean: 4.01
        stiffness_high_pressure_amplitude: 0.4
        variation_frequency: 2.0
        a: 0.5e-4
        b: 0.6e-2
        c: 0.05
        stiffness_switch_pressure_kpa: 330.0
      friction:                # d(x, t) of (3): off, as in the paper
        coulomb: 0.0
        viscous: 0.0
        velocity_scale: 0.01
      noise:                   # the rig's length sensor; its velocity field is not read
        position_std: 1.0e-5   # m (std)
        velocity_std: 0.0
        seed: 1
    initial_state:
      mode: on_orbit           # x(0) = x_r(0): the paper's initial condition

pm_ilc_controller:
  ros__parameters:
    controller:
      law: blf_ilc             # the paper's BLF-ILC; p_ilc | pd: the baselines (docs/baselines.md)
    gains:
      p: 100.0
      q: 100.0
      k1: 10.0
      k2: 50.0
    bounds:
      kb1: 0.0048
      kb2: 0.006
    robust:
      # Not given in the paper; derived from the model (docs/paper_decisions.md, decision 4):
      g_min: 0.0498            # <= c - |a| ks2 - |b| ks1 = 0.0498725
      alpha: 0.0061            # >= sqrt(a^2 + b^2) = 0.0060002
      beta: 0.0                # no friction
      switching: sign          # the paper's exact signum
      boundary_layer_width: 0.0006
    projection:
      u_ilc_bound: 30.0        # kPa, >= sup|u_r(t)| = 10.8 kPa along the reference
      theta_bound: [10.0, 1.0] # >= sup|K(t)| = 5.80, sup|B(t)| = 0.792
    barrier:
      clamp_ratio: 0.97       # <= 0.977 keeps the sampled learning step from overshooting
    estimator:                 # docs/estimation.md
      kind: kalman             # a steady-state Kalman filter on the model (2)
      sensing: length          # x1 only: x2 is estimated
      position_std: 1.0e-5     # m: the sensor's noise as the controller knows it
      velocity_std: 0.0        # not read with sensing = length
      process_std: 0.015       # m/s^2: the model's acceleration error (Fig. 2's B(t), K(t))
      model:                   # the controller's nominal model (2)
        stiffness: 4.01        # K above 330 kPa (P0 = 338.5 kPa lies there)
        damping: 0.705         # mean of inflation 0.69 and deflation 0.72
        input_gain: [0.5e-4, 0.6e-2, 0.05]   # a, b, c
    # The baselines' gains (used only with controller.law = p_ilc / pd; derived in
    # pm_ilc_controller/baselines.py). They report sigma, gamma2 and the margins with
    # k1, kb1, kb2 above, and P-type ILC projects onto projection.u_ilc_bound.
    p_ilc:
      gain: 14.0               # L (kPa s/m) = B/c at B = 0.7 1/s; converges for 0 < L < 2 B/g = 24.8
    pd:
      kp: 10000.0              # kPa/m: (k1 k2 - K)/c, the closed-loop poles -k1, -k2 of the BLF law's linear part
      kd: 1200.0               # kPa s/m: (k1 + k2 - B)/c
