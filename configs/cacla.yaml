# Table 1, CACLA: any w > 0 (paper Sections 1.1.1 and 3.3, Figure 3).
name: cacla
algorithm: cacla
system: pendulum
runs: 20
trials: 1000
gamma: 0.5
seed: 5
paper_end_time: 20.50
checkpoint_every: 50
compile: true          # each training step as one torch.compile graph (safe_rl/training/step.py)
cacla:
  alpha_critic: 0.3
  alpha_actor: 0.1
  sigma_start: 0.225
  sigma_end: 0.0
  actor_init: 0.5       # initial actor output in units of param_unit (the pendulum's: u_max; the paper does not say)
  actor_target: applied # move toward the w that was applied (after the safety mapping)
rbf:
  centers: [34, 31]
  width_scale: 1.0
  normalize: false
integrator:
  method: dopri5        # the paper's ode45 method (Dormand-Prince), CLF-aware: L cannot rise by integration error
  rtol: 1.0e-6
  atol: 1.0e-9
  compile: true         # the fallback when the native kernel cannot be built
  native: true          # the whole interval as one C loop (safe_rl/integration/native.py)
