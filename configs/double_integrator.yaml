# CACLA on the double integrator: the agent picks where, inside the interval of
# torques that make L = xᵀPx fall at rate α (|u| <= 1), the base controller acts: w = 0 is the
# lowest admissible torque, w = 1 the highest. Every w is safe. The end-times of constant w and
# the time-optimal bound under |u| <= 1 alone: `safe-rl bound --system double_integrator`.
name: double_integrator
algorithm: cacla
system: double_integrator
runs: 10
trials: 300
gamma: 0.9              # 10 decisions per second: a longer horizon than the pendulum's 0.5
seed: 11
checkpoint_every: 50
cacla:
  alpha_critic: 0.3
  alpha_actor: 0.1
  sigma_start: 0.3      # absolute, in units of w
  sigma_end: 0.0
  actor_init: 0.5       # the middle of the admissible interval
  actor_target: applied
rbf:
  centers: [21, 21]     # over the invariant ellipse's bounding box (system.feature_box)
  width_scale: 1.0
  normalize: false
integrator:
  # 20 RK4 substeps (5 ms): w = 0 and w = 1 are bang-bang, so the torque jumps inside a step;
  # coarser steps need the integrator's CLF-aware refinement near the goal
  # (tests/test_double_integrator.py). dopri5 resolves the switches too, by rejecting steps at
  # each, which costs more per decision.
  method: rk4
  substeps: 20
  chunk: 20
  compile: false
