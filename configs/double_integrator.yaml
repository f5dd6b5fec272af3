# CACLA on the double integrator: the agent picks where, inside the interval of
# torques that make L = xᵀPx fall at rate α (|u| <= 1), the base controller acts: w = 0 is the
# lowest admissible torque, w = 1 the highest. Every w is safe. Constant w: 2.91 s at best
# (w = 0.31), 5.68 s at w = 0.5; time-optimal under |u| <= 1 alone: 2.0 s (`safe-rl bound`).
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
  # 20 RK4 substeps (5 ms), not 5: w = 0 and w = 1 are bang-bang, so the torque jumps inside a
  # step. With 5 substeps L rose by up to 5.5e-5 over an interval near the goal (34 audit
  # violations in 300 trials); with 20 none (tests/test_double_integrator.py). dopri5 is exact
  # too but its step rejections at every switch cost about 3x more per step (160 vs 57 ms here).
  method: rk4
  substeps: 20
  chunk: 20
  compile: false
