# The reading of the paper's open choices closest to its Table 1 (REPRODUCTION.md): narrower RBF
# units, greedy ties to the first action, CACLA's actor started at w = u_max; every experiment of
# Table 1 at the paper's length, on Table 1's integrator.
#   safe-rl sweep configs/sweeps/closest_to_paper.yaml --out out/closest_to_paper
base: ../table1.yaml
points:
  - {rbf.width_scale: 0.7, sarsa.tie_break: first, cacla.actor_init: 1.0}
