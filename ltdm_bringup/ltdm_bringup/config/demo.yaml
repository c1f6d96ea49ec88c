# The README's main job: a short real experiment (8-17 s on 2 cores once .venv exists).
# A shortened sine trial (the whole path, traversed in 20 s) and eight DDILC iterations.
experiment:
  controller: ddilc
  iterations: 8
  return_mode: reset
trajectory:
  kind: sine
  duration: 20.0
sim:
  payload: 0.0
record:
  enabled: true
  dir: runs
