# Beyond the paper: can a learner in the safe family reach the best constant controller (19.08 s)?
# A longer horizon (gamma) makes far-from-goal values informative; the actor can start at w = u_max.
#   safe-rl sweep configs/sweeps/beyond_paper.yaml --out out/beyond_paper
base: [../cacla.yaml, ../sarsa4.yaml]
overrides:
  runs: 10
grid:
  gamma: [0.9, 0.99]
  cacla.actor_init: [0.5, 1.0]
