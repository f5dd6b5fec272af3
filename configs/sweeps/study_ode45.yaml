# The Dormand-Prince (ode45's method) in training, integrated in C: at the tight default (rtol
# 1e-6, atol 1e-9, the loosest training accepts: looser tolerances, MATLAB's defaults among
# them, let integration error raise L past the audit's tolerance) and a hundred times tighter;
# every experiment of Table 1 at the paper's length.
#   safe-rl sweep configs/sweeps/study_ode45.yaml --out out/study_ode45
base: ../table1.yaml
points:
  - {integrator.method: dopri5, integrator.rtol: 1.0e-6, integrator.atol: 1.0e-9}
  - {integrator.method: dopri5, integrator.rtol: 1.0e-8, integrator.atol: 1.0e-11}
