# `ltdm up arm` and launch/arm.launch.py: the driver (UDP to the EtherCAT hub) + the controller.
# ROS params-file format; nested keys are the dotted parameter names.
ltdm_driver:
  ros__parameters:
    hub_host: 127.0.0.1   # launch argument hub_address:=host[:port]
    hub_port: 47100
    rate_hz: 1000.0

ltdm_controller:
  ros__parameters:
    use_sim_time: false
    autostart: false      # on the hardware the operator starts: /ltdm/experiment/start
    ee_source: model      # the hub has no hand sensor: forward kinematics of the joint angles
    experiment:
      controller: ddilc
      iterations: 10
      return_mode: move   # 'reset' is for the sim only
      return_duration: 2.0
      # the hold after the move ends when the arm is within start_tolerance (rad) and still,
      # at the latest after settle_time (s): ILC learns from trials that start alike
      settle_time: 6.0
      start_tolerance: 0.0005
    trajectory:
      kind: sine
      duration: 60.0
    # Actuator/latency compensation between the Hill model and the cables
    # (docs/robustness.md). These values match the sim's prototype preset (2 ms
    # latency, 5 ms force loop, 4096-count motor encoders); measure your hub's
    # round trip and your motors' force-loop time constant and set them here.
    compensation:
      predict_time: 0.004
      force_lag_tau: 0.005
      lead_limit: 50.0
      length_filter: 0.02
    record:
      enabled: true
      dir: ltdm_logs
