# The paper's Section V simulation, bound case 2: kb1 = 0.0038 m, kb2 = 0.0045 m/s.
# A ROS 2 parameters file: `--ros-args --params-file paper_case2.yaml` for every
# node, and `pm_ilc_offline --scenario paper_case2.yaml` for the offline run.
# Units: SI (m, s, m/s), except u = P - P0 and its bounds, in kPa (the paper's).
/**:
  ros__parameters:
    scenario_name: paper_case2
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
      position_tolerance: 1.0e-6  # m: a first state this close to x_r(0) needs no lead-in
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
      noise:                   # sensor noise: off, as in the paper
        position_std: 0.0
        velocity_std: 0.0
        seed: 0
    initial_state:
      mode: on_orbit           # x(0) = x_r(0): the paper's initial condition

pm_ilc_controller:
  ros__parameters:
    controller:
      law: blf_ilc             # the paper's BLF-ILC; p_ilc | pd | pd_ilc: the baselines (docs/baselines.md)
    gains:
      p: 100.0
      q: 100.0
      k1: 10.0
      k2: 50.0
    bounds:
      kb1: 0.0038
      kb2: 0.0045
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
    # The baselines' gains (used only with controller.law = p_ilc / pd / pd_ilc; derived in
    # pm_ilc_controller/baselines.py). They report sigma, gamma2 and the margins with
    # k1, kb1, kb2 above, and P-type ILC projects onto projection.u_ilc_bound.
    p_ilc:
      gain: 14.0               # L (kPa s/m) = B/c at B = 0.7 1/s; converges for 0 < L < 2 B/g = 24.8
    pd_ilc:
      gain: 0.5                # share of the PD's effort learned per iteration (PD + P-type ILC)
    pd:
      kp: 1970000.0            # kPa/m: (wc^2 - K)/c, a double closed-loop pole at -wc, wc = 2 pi fs / 20 = 314 1/s
      kd: 12600.0              # kPa s/m: (2 wc - B)/c (docs/baselines.md, the tuning rule)
