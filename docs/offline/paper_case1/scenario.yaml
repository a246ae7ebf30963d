/**:
  ros__parameters:
    scenario_name: paper_case1
    sample_rate: 1000.0
    nominal_pressure: 338536.0
    valve:
      min_pressure: 0.0
      max_pressure: 800000.0
    constraints:
      position_limit: 0.02
      velocity_limit: 0.15
    trajectory:
      kind: sinusoid
      amplitude: 0.015
      offset: 0.0
      period: 1.0
      file: ''
    alignment:
      lead_in_duration: 1.0
      dwell: 0.75
      position_tolerance: 1.0e-06
      velocity_tolerance: 1.0e-05
pm_sim:
  ros__parameters:
    plant:
      model: benchmark
      substeps: 1
      friction:
        coulomb: 0.0
        viscous: 0.0
        velocity_scale: 0.01
      noise:
        position_std: 0.0
        velocity_std: 0.0
        seed: 0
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
        a: 5.0e-05
        b: 0.006
        c: 0.05
        stiffness_switch_pressure_kpa: 330.0
      physical:
        damping_inflation_slope: 0.000227
        damping_inflation_offset: 2435.0
        damping_deflation_slope: 0.0032
        damping_deflation_offset: 2522.0
        stiffness_low_slope: -0.21
        stiffness_low_offset: 90000.0
        stiffness_high_slope: 0.011
        stiffness_high_offset: 18000.0
        stiffness_switch_pressure: 330000.0
        force_slope: 0.0022
        force_offset: -202.32
        load_weight: 35.0
        gravity: 9.80665
    initial_state:
      mode: on_orbit
      position: 0.0
      velocity: 0.0
pm_ilc_controller:
  ros__parameters:
    gains:
      p: 100.0
      q: 100.0
      k1: 10.0
      k2: 50.0
    bounds:
      kb1: 0.0048
      kb2: 0.006
    robust:
      g_min: 0.0498
      alpha: 0.0061
      beta: 0.0
      switching: sign
      boundary_layer_width: 0.0006
    projection:
      u_ilc_bound: 30.0
      theta_bound:
      - 10.0
      - 1.0
    barrier:
      clamp_ratio: 0.97
    controller:
      law: blf_ilc
    p_ilc:
      gain: 14.0
    pd:
      kp: 10000.0
      kd: 1200.0
