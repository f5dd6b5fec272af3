# Table 1, SARSA1: SARSA choosing w from {0.1, 1.0}·u_max (paper Section 3.3, Figure 2).
name: sarsa1
algorithm: sarsa
system: pendulum
runs: 20
trials: 1000
gamma: 0.5
seed: 1
paper_end_time: 37.99
checkpoint_every: 50
compile: true          # each training step as one torch.compile graph (safe_rl/training/step.py)
sarsa:
  alpha: 0.3
  epsilon_start: 0.1
  epsilon_end: 0.0
  values: [0.1, 1.0]        # in units of param_unit (the pendulum's: u_max), see docs/config.md
rbf:
  centers: [34, 31]     # 1054 units over theta in [-pi, pi) (periodic) x theta_dot in [-3, 3]
  width_scale: 1.0
  normalize: false
integrator:
  method: dopri5        # the paper's ode45 method (Dormand-Prince), CLF-aware: L cannot rise by integration error
  rtol: 1.0e-6
  atol: 1.0e-9
  compile: true         # the fallback when the native kernel cannot be built
  native: true          # the whole interval as one C loop (safe_rl/integration/native.py)
