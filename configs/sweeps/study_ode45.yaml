# The Dormand-Prince (ode45's method) in training, integrated in C, at two tolerances beside
# Table 1's (rtol 1e-6, atol 1e-9): MATLAB's defaults (rtol 1e-3, atol 1e-6; the CLF-aware step
# acceptance keeps L from rising at any tolerance) and a hundred times tighter than Table 1's;
# every experiment of Table 1 at the paper's length.
#   safe-rl sweep configs/sweeps/study_ode45.yaml --out out/study_ode45
base: ../table1.yaml
points:
  - {integrator.method: dopri5, integrator.rtol: 1.0e-3, integrator.atol: 1.0e-6}
  - {integrator.method: dopri5, integrator.rtol: 1.0e-8, integrator.atol: 1.0e-11}
