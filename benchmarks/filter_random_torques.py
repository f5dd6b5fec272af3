"""Uniform random torques with and without the CLF safety filter: how often ``L`` rises.

For each system, 32 lanes × 60 steps of uniform random torques in the bounds, from the start
(``env.step_and_maybe_reset``), ``α = 0``; prints, per row, the lane-steps where the audit flagged
a rise, the largest rise of ``L`` and the filter's infeasible steps:

    python benchmarks/filter_random_torques.py [--lanes 32 --steps 60]

Rows: the unprotected baseline, the filter as ``make_env(..., safety_filter=0)`` builds it, and
for the cart-pole the exact projection (``band = 0``) beside the blended one, at RK4 × 40 and
× 80 and the env's default dopri5. (The exact projection under dopri5 is not run: its
discontinuous feedback collapses the step size.)
"""

from __future__ import annotations

import argparse
import time

import torch
from torchrl.envs import Compose, TransformedEnv

from safe_rl.envs import CLFEnv
from safe_rl.integration.integrator import IntegratorConfig
from safe_rl.systems import make_system
from safe_rl.systems.torque_filter import RawTorque
from safe_rl.transforms import CLFSafetyFilter, LyapunovConstraint


def rollout(system_name: str, filtered: bool, band: float | None, integrator: IntegratorConfig,
            lanes: int, steps: int, seed: int = 0) -> tuple[int, float, int]:
    """``(flagged lane-steps, largest rise of L, infeasible filter steps)``."""
    system = RawTorque(make_system(system_name))
    transforms = [LyapunovConstraint(system)]
    if filtered:
        transforms.append(CLFSafetyFilter(0.0, band=band))
    env = TransformedEnv(CLFEnv(system, lanes, integrator=integrator), Compose(*transforms))
    gen = torch.Generator().manual_seed(seed)
    lo, hi = system.param_low, system.param_high
    td = env.reset()
    flagged, largest = 0, 0.0
    for _ in range(steps):
        td["action"] = lo + (hi - lo) * torch.rand(lanes, 1, dtype=torch.float64, generator=gen)
        td, root = env.step_and_maybe_reset(td)
        nxt = td["next"]
        flagged += int(nxt["lyapunov_violation"].sum())
        rise = nxt["lyapunov"] - nxt["lyapunov_before"].clamp_min(0.0)
        largest = max(largest, float(rise.max()))
        td = root
    infeasible = env.transform[1].totals["infeasible"] if filtered else 0
    return flagged, largest, infeasible


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--lanes", type=int, default=32)
    p.add_argument("--steps", type=int, default=60)
    args = p.parse_args()
    rk4 = {n: IntegratorConfig(method="rk4", substeps=n, chunk=n) for n in (40, 80)}
    dopri5 = IntegratorConfig()
    rows = []
    for name in ("pendulum", "double_integrator"):
        rows += [(name, "no filter", False, None, "rk4 × 40", rk4[40]),
                 (name, "filter", True, None, "rk4 × 40", rk4[40])]
    rows += [("cart_pole", "no filter", False, None, "rk4 × 40", rk4[40]),
             ("cart_pole", "exact projection (band 0)", True, 0.0, "rk4 × 40", rk4[40]),
             ("cart_pole", "exact projection (band 0)", True, 0.0, "rk4 × 80", rk4[80]),
             ("cart_pole", "filter (band 1)", True, None, "rk4 × 40", rk4[40]),
             ("cart_pole", "filter (band 1)", True, None, "rk4 × 80", rk4[80]),
             ("cart_pole", "filter (band 1)", True, None, "dopri5 1e-6", dopri5)]
    lane_steps = args.lanes * args.steps
    print(f"uniform random torques, {args.lanes} lanes x {args.steps} steps = {lane_steps} lane-steps, alpha = 0")
    print(f"{'system':<18} {'torque':<27} {'integrator':<12} {'flagged':>8} {'largest rise':>13} "
          f"{'infeasible':>10} {'s':>6}")
    for system, label, filtered, band, method, cfg in rows:
        start = time.perf_counter()
        flagged, largest, infeasible = rollout(system, filtered, band, cfg, args.lanes, args.steps)
        print(f"{system:<18} {label:<27} {method:<12} {flagged:>8} {largest:>13.2e} {infeasible:>10} "
              f"{time.perf_counter() - start:>6.1f}", flush=True)


if __name__ == "__main__":
    main()
