# MATLAB's ode45 defaults (rtol 1e-3, atol 1e-6) against the tight Dormand-Prince (rtol 1e-6,
# atol 1e-9), in training; every experiment of Table 1 at the paper's length.
#   safe-rl sweep configs/sweeps/study_ode45.yaml --out out/study_ode45
base: ../table1.yaml
points:
  - {integrator.method: dopri5, integrator.rtol: 1.0e-3, integrator.atol: 1.0e-6}
  - {integrator.method: dopri5, integrator.rtol: 1.0e-6, integrator.atol: 1.0e-9}
