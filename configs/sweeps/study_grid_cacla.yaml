# CACLA's two factors that moved it most (configs/sweeps/study_factors.yaml), combined: the actor
# starts at w = u_max, with narrower or wider units.
#   safe-rl sweep configs/sweeps/study_grid_cacla.yaml --out out/study_grid_cacla
base: ../cacla.yaml
points:
  - {cacla.actor_init: 1.0, rbf.width_scale: 0.7}
  - {cacla.actor_init: 1.0, rbf.width_scale: 1.5}
