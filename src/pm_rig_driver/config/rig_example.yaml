# pm_rig_driver's own parameters (docs/rig.md "Parameters"): a second params file
# beside the scenario,
#   pm_bringup --plant rig --rig-params src/pm_sim_node/config/rig_example.yaml
#   python -m pm_rig_driver.driver_node --ros-args --params-file <scenario.yaml> \
#       --params-file src/pm_sim_node/config/rig_example.yaml
# The scenario gives sample_rate, nominal_pressure (P0) and the valve range.
pm_rig_driver:
  ros__parameters:
    device:
      backend: serial           # or 'package.module:Class' (docs/rig.md "Other boards")
    serial:
      port: /dev/ttyACM0        # better: a /dev/serial/by-id/... path, stable across replugs
      baud: 921600              # 8N1; a USB CDC-ACM board ignores it
    link:
      hello_timeout: 1.0        # s for the board's $H after $I
      silence_timeout: 0.1      # s without a sample: link silent, safe pressure written (WARN)
      reconnect_period: 0.25    # s between attempts to reopen a lost port
      fault_after: 1.0          # s silent/disconnected: ERROR, latched by the controller (0 = never)
      max_bad_frames: 50        # corrupted frames per second beyond which the link is a fault
    safe_pressure: 338536.0     # Pa (absolute) written on faults, silence, reconnect, trial end: P0
    sensor:
      position_offset: 0.0      # m subtracted from the board's position (x1 = 0 at the P0 equilibrium)
