# CACLA on the cart-pole swing-up: the agent picks the damping gain w of the
# energy-pumping law F = clip(-(w·v + a)/b), which makes the CLF
# L = ½k_E·E² + ½k_v·v² + ½k_x·x² fall as L̇ = -w·v² (safe_rl/systems/cart_pole.py). Every w keeps
# L from rising on the whole start level set (|F| <= 25 N is proved enough there), and with it the
# cart inside |x| < 1 m; small w swings the cart wide and pumps hard, large w pumps gently. The
# end-times of constant w and the best one: `safe-rl bound --system cart_pole`.
name: cart_pole
algorithm: cacla
system: cart_pole
runs: 10
trials: 200
gamma: 0.9              # 4 decisions per second
seed: 13
checkpoint_every: 50
cacla:
  alpha_critic: 0.3
  alpha_actor: 0.1
  sigma_start: 0.5      # absolute, in units of w
  sigma_end: 0.0
  actor_init: 2.5       # a mid-range gain, not the best constant one
  actor_target: applied
rbf:
  centers: [5, 5, 15, 9]  # x, v, θ, θ̇ over system.feature_box (675 + 2700 units)
  width_scale: 1.0
  normalize: false
integrator:
  method: rk4
  substeps: 10          # 25 ms steps (tests/test_cart_pole.py holds them to finer integration)
  chunk: 10
  compile: true
