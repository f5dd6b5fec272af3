"""End-time error and stage evaluations per interval: RK4 × 40 against the Dormand-Prince.

For constant ``w`` from the start state, each integrator's end-time (``safe_rl`` env, the
method as configured) against a tight scipy RK45 solve of the same law (``tests/reference.py``),
and the stage evaluations one interval costs: 160 for RK4 × 40; for dopri5 six per step
attempt, the attempts counted along each trajectory. Violations are the audit's flags.

    python benchmarks/integrator_accuracy.py
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import torch

from safe_rl import make_env
from safe_rl.evaluation import parameter_steps
from safe_rl.integration import Integrator
from safe_rl.integration.integrator import IntegratorConfig
from safe_rl.systems import Pendulum

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
import reference  # noqa: E402  (the scipy oracle the tests hold the package to)

FRACTIONS = (0.1, 0.5, 0.9, 1.0, 2.0)  # w in units of u_max
CONFIGS = {
    "rk4, 40 substeps (native)": IntegratorConfig(method="rk4", substeps=40, native=True),
    "dopri5 rtol 1e-5, atol 1e-8": IntegratorConfig(method="dopri5", rtol=1e-5, atol=1e-8, native=True),
    "dopri5 rtol 1e-6, atol 1e-9": IntegratorConfig(method="dopri5", rtol=1e-6, atol=1e-9, native=True),
    "dopri5 rtol 1e-3, atol 1e-6 (MATLAB)": IntegratorConfig(method="dopri5", rtol=1e-3, atol=1e-6, native=True),
}


def end_times(config: IntegratorConfig) -> tuple[list[float], int]:
    """Each ``w``'s end-time as a lane of one env, and the audit's violations over all steps."""
    env = make_env("pendulum", num_envs=len(FRACTIONS), integrator=config)
    u_max = env.base_env.system.params.u_max
    action = torch.tensor([[f * u_max] for f in FRACTIONS], dtype=torch.float64)
    end, violations = [math.nan] * len(FRACTIONS), 0
    for nxt in parameter_steps(env, action):
        for i in range(len(FRACTIONS)):
            if math.isnan(end[i]):
                violations += int(nxt["lyapunov_violation"][i])
                if bool(nxt["terminated"][i]):
                    end[i] = float(nxt["time"][i])
    return end, violations


def evaluations(config: IntegratorConfig) -> str:
    """Stage evaluations per interval along the trajectories (a range over the ``w``)."""
    if config.method == "rk4":
        return f"{4 * config.substeps}"
    p = Pendulum()
    integ = Integrator(p.closed_loop_prepared, p.goal_event, 0.25, config, prepare=p.prepare_param,
                       native=p.native_system())
    per_interval = []
    for f in FRACTIONS:
        x, w = p.start_state(1), torch.full((1, 1), f * p.params.u_max, dtype=torch.float64)
        attempts, n = 0, 0
        while n < p.max_steps:
            r = integ(x, w)
            attempts, n = attempts + r.attempts, n + 1
            x = p.wrap(r.x)
            if bool(r.hit.any()):
                break
        per_interval.append(6 * attempts / n)
    return f"{min(per_interval):.1f}-{max(per_interval):.1f}"


def main() -> None:
    torch.set_num_threads(1)
    exact = [reference.constant_w_end_time(f * reference.U_MAX, rtol=1e-9, atol=1e-11) for f in FRACTIONS]
    print("end-time error (ms) at w = " + " / ".join(f"{f:g}" for f in FRACTIONS) + " ·u_max; scipy: "
          + ", ".join(f"{e:.3f}" for e in exact) + " s")
    for name, config in CONFIGS.items():
        end, violations = end_times(config)
        errors = " / ".join(f"{1000 * (e - x):+.2f}" for e, x in zip(end, exact))
        print(f"{name:38s} {errors}  | {evaluations(config)} stage evaluations per interval | "
              f"{violations} violations")


if __name__ == "__main__":
    main()
