# A tiny sweep (seconds): CACLA's RBF width, two values besides the default, 2 runs x 5 trials.
#   safe-rl sweep configs/sweeps/smoke.yaml --out out/sweep-smoke
base: ../cacla.yaml
overrides:
  runs: 2
  trials: 5
  checkpoint_every: 2
  integrator.compile: false
vary:
  rbf.width_scale: [0.5, 2.0]
