# Default configuration of `ltdm run` (the embedded MuJoCo arm, no ROS).
# Every name is listed, with its range and unit, by `ltdm params`;
# override any of them with `--set name=value`.
experiment:
  controller: ddilc
  iterations: 10
  return_mode: reset     # the sim can reset between trials; the hardware moves back
trajectory:
  kind: sine
  duration: 60.0         # s, the paper's trial
  period: 0.2            # m
  amplitude: 0.15        # m
  cycles: 2.0
ddilc:
  # The Q-filter's cut-off suits the path's speed: on the 60 s trial 1 Hz converges to
  # ~0.03 mm and stays flat over 40 iterations, where the 3 Hz default (right for the
  # few-second trials of the tests and the demo) bottoms out at 0.30 mm and creeps up.
  q_cutoff: 1.0          # Hz
pilc:
  q_cutoff: 1.0          # Hz, the same Q-filter for the P-type ILC baseline
sim:
  payload: 0.0           # kg
  effects:
    preset: none         # none | prototype
record:
  enabled: true
  dir: runs
