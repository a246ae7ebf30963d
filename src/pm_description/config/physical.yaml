# The physical plant: the three-element model (1) with the paper's Section V
# coefficients (pressure in Pa, a 35 N load, P0 = 338.536 kPa; x = x_s - x0 with
# x0 = 23.4 mm), learning inside every constraint (docs/physical.md).
# A ROS 2 parameters file: `--ros-args --params-file physical.yaml` for every node,
# `pm_ilc_offline --scenario physical.yaml` offline.
# At this scale the muscle is stiff and heavily damped (K/M = 6087 1/s^2, B/M = 704
# inflating and 1010 1/s deflating) and the input gain is ~11x the benchmark's:
# holding the orbit takes 9-186 kPa above P0, so u_ilc starts from the desired input of
# the model linearised at P0 (learning.initial_input), and the reference stays in
# P0's stiffness branch (P > 330 kPa), where (2) with constant a, b, c holds.
/**:
  ros__parameters:
    scenario_name: physical
    sample_rate: 1000.0
    nominal_pressure: 338536.0   # P0 (Pa); u = P - P0 is in kPa inside the law
    valve:
      min_pressure: 0.0
      max_pressure: 800000.0   # Pa (8 bar supply)
    constraints:
      position_limit: 0.02     # k_s1 (m)
      velocity_limit: 0.15     # k_s2 (m/s)
    trajectory:
      kind: sinusoid           # x1r = 0.008 + 0.005 sin(2 pi t): P stays above 330 kPa
      amplitude: 0.005
      offset: 0.008
      period: 1.0
      file: ''
    alignment:
      lead_in_duration: 1.0
      position_tolerance: 1.0e-6
      velocity_tolerance: 1.0e-5

pm_sim:
  ros__parameters:
    plant:
      model: physical          # the three-element model (1), Section V
      substeps: 1
      physical:
        damping_inflation_slope: 2.27e-4    # B(P) = B1 P + B0 (N s/m, P in Pa)
        damping_inflation_offset: 2435.0
        damping_deflation_slope: 3.2e-3
        damping_deflation_offset: 2522.0
        stiffness_low_slope: -0.21          # K(P) = K1 P + K0 (N/m), P <= 330 kPa
        stiffness_low_offset: 9.0e4
        stiffness_high_slope: 0.011         # P > 330 kPa
        stiffness_high_offset: 1.8e4
        stiffness_switch_pressure: 3.3e5
        force_slope: 0.0022                 # F(P) = F1 P + F0 (N)
        force_offset: -202.32
        load_weight: 35.0                   # N
        gravity: 9.80665
      friction:
        coulomb: 0.0
        viscous: 0.0
        velocity_scale: 0.01
      noise:
        position_std: 0.0
        velocity_std: 0.0
        seed: 0
    initial_state:
      mode: on_orbit

pm_ilc_controller:
  ros__parameters:
    controller:
      law: blf_ilc
    gains:
      p: 1000.0                # the slow plant (x/u ~ c/K = 9e-5 m/kPa) needs a large p
      q: 100.0
      k1: 10.0
      k2: 50.0
    bounds:
      kb1: 0.0048              # < ks1 - sup|x1r| = 0.02 - 0.013 (Remark 2)
      kb2: 0.04                # < ks2 - sup|x2r| - k1 kb1 = 0.0706; wide enough for the
                               # damping's jump at an inflation/deflation switch (~0.01 m/s/ms)
    robust:
      # From the model (2) at P0 (pm_ilc_controller.preconditions.suggest_bounds):
      g_min: 0.34              # <= c - |a| ks2 - |b| ks1 = 0.3483 (deflation a)
      alpha: 3.25              # >= sqrt(a^2 + b^2) = 3.2099
      beta: 0.0
      switching: boundary_layer   # sgn() chatters the valve between inflation and
      boundary_layer_width: 0.004 # deflation, whose damping differs by 43 %
    projection:
      u_ilc_bound: 250.0       # kPa, >= sup|u_r(t)| = 189.4 kPa
      theta_bound: [6700.0, 1120.0]  # >= sup K = 6087, sup B = 1010
    barrier:
      clamp_ratio: 0.55        # <= 0.5829: dt g_sup p < 1 at the clamp for p = 1000
    learning:
      q_filter_cutoff_hz: 10.0    # docs/learning.md: keeps the learning stable
      q_filter_order: 2
      forgetting: 0.0
      initial_input: nominal_model  # u_ilc_0: the desired input of (2) at P0
    p_ilc:
      gain: 14.0
    pd_ilc:
      gain: 0.5
    pd:                        # the rule of docs/baselines.md on model (1): (wc^2 - K)/c;
      kp: 170000.0             # 2 wc < B (the muscle's own damping is larger): kd minimal
      kd: 1.0
