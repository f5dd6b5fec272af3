# A search on Ray Tune (about a minute on 2 cores): CACLA's RBF width, initial actor output and
# discount, 12 samples of 2 runs x 30 trials; Optuna's TPE after 4 random samples, ASHA stopping the
# poor samples after 5, 10 and 20 training trials.
#   safe-rl sweep configs/sweeps/search_cacla.yaml --out out/search-cacla
base: ../cacla.yaml
overrides:
  runs: 2
  trials: 30
  compile: false
  integrator.compile: false
search:
  space:
    rbf.width_scale: {loguniform: [0.5, 2.0]}
    cacla.actor_init: {uniform: [-1.0, 1.0]}
    gamma: {uniform: [0.8, 0.99]}
  metric: {window: 10}        # mean end-time (s) over each run's last 10 trials; lower is better
  samples: 12
  algorithm: optuna
  startup: 4
  scheduler: {asha: {grace_trials: 5, reduction_factor: 2}}
  seed: 0
