# The paper's open choices, one factor at a time from the defaults, every experiment of Table 1
# at the paper's length (20 runs x 1000 trials). About 40 experiments: an hour on 2 cores.
#   safe-rl sweep configs/sweeps/study_factors.yaml --out out/study_factors
# A key of one algorithm (sarsa.*, cacla.*) is trained only for that algorithm's experiments.
base: ../table1.yaml
vary:
  rbf.width_scale: [0.7, 1.5]       # sigma_j = (width_scale * spacing)^2 in eq. 18
  rbf.normalize: [true]             # normalised RBF activations
  rbf.periodic_offset: [0.5]        # theta's centres halfway between the default ones
  system_params.taper: [false]      # no taper of the pump below G2
  sarsa.tie_break: [first]          # greedy ties to the first (smaller) w
  sarsa.q_init: [-2.0]              # Q starts at -1/(1 - gamma), the value far from the goal
  cacla.actor_init: [0.25, 1.0]     # the actor's first output, in units of u_max
