# `ltdm run --config ltdm_bringup/ltdm_bringup/config/prototype.yaml`: the hardware-like sim
# (EffectsConfig.prototype(): 2-period command latency, 5 ms force-loop lag, sheath friction,
# sensor noise, encoder quantisation, angle calibration bias) with the controller's
# actuator/latency compensation matched to it. See docs/robustness.md for the numbers.
#
# On the hardware (arm.yaml's ltdm_controller), use the same `compensation:` block with
# the measured values: predict_time ~ command round trip + 1-2 ms, force_lag_tau = the
# motor force loop's time constant, length_filter ~ 20 ms when the lengths come from
# motor encoders (15 um steps at the 10 mm winch).
experiment:
  controller: ddilc
  iterations: 40         # the paper's prototype figure
  return_mode: reset     # sim only; the hardware moves back (return_mode: move)
trajectory:
  kind: sine
  duration: 60.0         # s
  period: 0.2            # m
  amplitude: 0.15        # m
  cycles: 2.0
ddilc:
  # As in run.yaml: on the 60 s trial the 1 Hz Q-filter learns further (0.49 mm at k = 19
  # with the effects, against 1.27 mm at the 3 Hz default that suits few-second trials).
  q_cutoff: 1.0          # Hz
pilc:
  q_cutoff: 1.0          # Hz, the same Q-filter for the P-type ILC baseline
cmc:
  # Twice the default bandwidth (40 rad/s): with this chain's compensation (its length
  # predictor damps the fast loop) it holds, and tracks at 6.08 mm against 11.27 mm at the
  # defaults (400, 40), which the ideal sim needs (there 1600/80 wobbles: docs/results.md).
  # (Twentieth session, with the sheath's static friction; 2.90 against 7.08 mm with the
  # old smooth friction law.)
  kp: 1600.0             # 1/s^2
  kv: 80.0               # 1/s
compensation:
  predict_time: 0.004    # s: 2 ms latency + 2 ms (the length predictor's phase lead)
  force_lag_tau: 0.005   # s: the preset's motor force loop, inverted
  lead_limit: 50.0       # N
  length_filter: 0.02    # s: complementary filter against the 15 um length quantisation
sim:
  payload: 0.0           # kg
  effects:
    preset: prototype
record:
  enabled: true
  dir: runs
