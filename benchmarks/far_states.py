"""The slowest step from absurd states: how long a lane that cannot be integrated takes to end.

For every shipped system, action mode (parameter, raw torque, filtered torque) and integrator
(native dopri5, eager dopri5, native RK4 × 40), one ``env.step`` from states whose coordinate ``i``
is set to each of ±1e3 … 1e300 on every lane; prints the slowest step of each row, which state it
came from and how many of its lanes ended non-finite:

    python benchmarks/far_states.py [--lanes 4 64]

The integrators end a lane that cannot proceed (``safe_rl.integration.dopri5``: non-finite, a
step below ``MIN_STEP``, or behind pace), so every row's slowest step is bounded.
"""

from __future__ import annotations

import argparse
import logging
import time

import torch

import safe_rl
from safe_rl.integration.integrator import IntegratorConfig

MODES = {"parameter": {}, "raw torque": {"action": "torque"},
         "filtered torque": {"action": "torque", "safety_filter": 0.0}}
INTEGRATORS = {"native dopri5": IntegratorConfig(native=True), "eager dopri5": IntegratorConfig(native=False),
               "native rk4x40": IntegratorConfig(method="rk4", substeps=40, native=True)}
MAGNITUDES = (1e3, 1e6, 1e10, 1e60, 1e300, -1e3, -1e10, -1e300)


def slowest_step(name: str, mode: dict, integrator: IntegratorConfig, lanes: int) -> tuple[float, int, float, int]:
    """``(seconds, coordinate, magnitude, non-finite lanes)`` of the slowest far-state step."""
    env = safe_rl.make_env(name, num_envs=lanes, integrator=integrator, **mode)
    system = env.base_env.system
    td = env.reset()
    action = torch.full((lanes, 1), 0.5 * (system.param_low + system.param_high), dtype=torch.float64)
    worst = (0.0, -1, 0.0, 0)
    for i in range(td["observation"].shape[-1]):
        for magnitude in MAGNITUDES:
            far = td.clone()
            far["observation"][:, i] = magnitude
            far["action"] = action
            start = time.perf_counter()
            out = env.step(far)
            seconds = time.perf_counter() - start
            if seconds > worst[0]:
                ended = int((~torch.isfinite(out["next", "observation"]).all(-1)).sum())
                worst = (seconds, i, magnitude, ended)
    return worst


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lanes", type=int, nargs="+", default=[4, 64])
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    # the cart-pole has no native closed loop: its "native" rows run the torch kernels (said here once)
    logging.getLogger("safe_rl.integration.integrator").setLevel(logging.ERROR)
    print("(the cart-pole has no native closed loop: its native rows run the torch integrator)")
    print(f"{'system':<18} {'mode':<16} {'integrator':<14} {'lanes':>5} {'slowest step':>12}  from")
    overall = 0.0
    for name in ("pendulum", "double_integrator", "cart_pole"):
        for mode_name, mode in MODES.items():
            for integ_name, integrator in INTEGRATORS.items():
                for lanes in args.lanes:
                    seconds, i, magnitude, ended = slowest_step(name, mode, integrator, lanes)
                    overall = max(overall, seconds)
                    print(f"{name:<18} {mode_name:<16} {integ_name:<14} {lanes:>5} {seconds:>10.3f} s  "
                          f"x[{i}] = {magnitude:g} ({ended} of {lanes} lanes non-finite)", flush=True)
    print(f"slowest step of all rows: {overall:.3f} s")


if __name__ == "__main__":
    main()
