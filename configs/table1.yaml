# The five experiments of Table 1; `safe-rl reproduce` runs them all.
name: table1
experiments: [sarsa1.yaml, sarsa2.yaml, sarsa3.yaml, sarsa4.yaml, cacla.yaml]
baselines: [1.0, 0.5]   # constant-w controller rows, in units of param_unit (the pendulum's: u_max)
