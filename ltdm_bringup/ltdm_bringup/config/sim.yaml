# `ltdm up sim` and launch/sim.launch.py: the sim node in lock-step + the controller, recording.
# ROS params-file format; nested keys are the dotted parameter names (experiment.iterations ...).
# Every value is checked against the node's ParamSet (see `ros2 param describe` or docs/ros.md).
ltdm_sim:
  ros__parameters:
    mode: lockstep        # one control period per command; publishes /clock
    substeps: 2
    payload: 0.0          # kg at the hand (launch argument payload:=...)
    seed: 0
    effects:
      preset: none        # or: prototype (noise, quantisation, friction, force-loop lag)

ltdm_controller:
  ros__parameters:
    use_sim_time: true    # the lock-step sim's /clock
    autostart: true       # start the experiment at the first measurement
    ee_source: topic      # the sim publishes the hand position
    # The command's local term (ltdm_msgs_py.command) matters when commands come late; in
    # lock-step each one is applied at the lengths it was computed at and the term changes
    # nothing (the same numbers to the bit), so it is off here: ~40 us less per period.
    # Set it true for the sim's realtime mode.
    command_stiffness: false
    experiment:
      controller: ddilc
      iterations: 10
      return_mode: move
      return_duration: 2.0
      # the hold after the move ends when the arm is within start_tolerance (rad) and still,
      # at the latest after settle_time (s): ILC learns from trials that start alike
      settle_time: 6.0
      start_tolerance: 0.0005
    trajectory:
      kind: sine
      duration: 60.0
    record:
      enabled: true
      dir: ltdm_logs
