# Table 1 with the fixed-step integrator instead of the Dormand-Prince: RK4 with 40 substeps per
# decision interval, in C, the same seeds (REPRODUCTION.md shows both tables).
#   safe-rl sweep configs/sweeps/table1_rk4.yaml --out out/table1_rk4
base: ../table1.yaml
points:
  - {integrator.method: rk4, integrator.substeps: 40, integrator.chunk: 10}
