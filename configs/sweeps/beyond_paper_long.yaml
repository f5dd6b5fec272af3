# The best learner of configs/sweeps/beyond_paper.yaml (CACLA, gamma 0.99), trained 3000 trials:
# does it reach the safe family's ceiling (19.08 s)?
#   safe-rl sweep configs/sweeps/beyond_paper_long.yaml --out out/beyond_paper_long
base: ../cacla.yaml
overrides:
  runs: 10
  trials: 3000
  gamma: 0.99
