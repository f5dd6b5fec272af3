# The factors that moved SARSA toward the paper (configs/sweeps/study_factors.yaml), combined:
# greedy ties to the first action, narrower units, theta's centres shifted by half a spacing.
# The other corners of the grid are points of the factor study (same code and seeds). CACLA is
# left out: no factor moved it by more than its spread.
#   safe-rl sweep configs/sweeps/study_grid.yaml --out out/study_grid
base: [../sarsa1.yaml, ../sarsa2.yaml, ../sarsa3.yaml, ../sarsa4.yaml]
points:
  - {sarsa.tie_break: first, rbf.width_scale: 0.7}
  - {sarsa.tie_break: first, rbf.width_scale: 0.7, rbf.periodic_offset: 0.5}
  - {sarsa.tie_break: first, rbf.periodic_offset: 0.5}
