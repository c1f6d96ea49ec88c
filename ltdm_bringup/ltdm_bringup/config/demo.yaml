# The README's main job: a short real experiment (about a minute here).
# A shortened sine trial (the whole path, traversed in 4 s) and a few DDILC iterations.
experiment:
  controller: ddilc
  iterations: 6
  return_mode: reset
trajectory:
  kind: sine
  duration: 4.0
sim:
  payload: 0.0
record:
  enabled: true
  dir: runs
