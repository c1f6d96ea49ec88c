# Thelen Hill-type muscle model of the LTDM-Arm (ltdm_control.muscle).
# Per-muscle values are a scalar, a list of 15 (arm.MUSCLE_NAMES order), or a mapping
# {default: x, <muscle_name>: y, ...}. SI units.

# Maximum isometric force F0 (N). null: arm.MAX_TENSION per channel, so full activation at
# optimal fiber length gives the motor's largest tension.
f0: null
# Tendon strain at F0.
eps0: 0.04
# Pennation angle at optimal fiber length (rad); the paper's "alpha = 1" read as alpha = 0.
pennation: 0.0

# Optimal fiber length and tendon slack length (m). null: derived from the length model's
# range over the joint box (params_for_lengths): the fiber spans fiber_range * l_opt while the
# tendon carries reference_force * F0.
l_opt: null
l_slack: null
fiber_range: [0.7, 1.3]
reference_force: 0.5
range_samples: 200

# Constants shared by all muscles (CurveConstants); omitted keys take the defaults.
curves:
  t_act: 0.010        # s
  t_deact: 0.040      # s
  a_min: 0.01
  gamma: 0.45         # Thelen's exp(-(l-1)^2/gamma); the seed's exp(-2(l-1)^2/gamma) is gamma = 0.225
  k_pe: 4.0
  eps0_m: 0.6
  af: 0.25
  flen: 1.4
  vmax: 10.0          # l_opt/s
  fv_threshold: 0.95
  k_toe: 3.0
  f_toe: 0.33
  damping: 0.1        # fiber damping (Millard 2013), F0 per v_max
  min_fiber: 0.2      # l_opt
  newton_iters: 4
  solve_tol: 1.0e-3   # stop when the fiber velocity / v_max changes less (tension error ~1e-5 F0)
