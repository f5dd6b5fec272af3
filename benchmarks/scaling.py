"""How the training loop's cost grows: lane-steps per second against lanes and against the RBF grid.

CACLA on the pendulum with Table 1's integrator (the native Dormand–Prince, CLF-aware), the
training step compiled, one thread. Two sweeps, each point a fresh ``train`` after a first call
that compiles (timed apart): lanes 1, 5, 20, 50, 200, 1000, 2000 at the paper's 34 × 31 grid, and
the grids 17 × 16, 34 × 31, 68 × 62 at 20 lanes. Prints a table and writes a plot:

    python benchmarks/scaling.py [--trials 10] [--plot docs/scaling.png]
"""

from __future__ import annotations

import argparse
import dataclasses

import torch

from safe_rl.integration.integrator import IntegratorConfig
from safe_rl.training import ExperimentConfig, train

LANES = (1, 5, 20, 50, 200, 1000, 2000)
GRIDS = ((17, 16), (34, 31), (68, 62))
INTEGRATOR = IntegratorConfig(method="dopri5", rtol=1e-6, atol=1e-9, native=True)


def rate(lanes: int, grid: tuple[int, int], trials: int) -> tuple[float, float]:
    """``(lane-steps/s, first-call seconds)`` of CACLA training on ``lanes`` lanes."""
    cfg = ExperimentConfig(name="scaling", algorithm="cacla", runs=lanes, trials=trials, seed=0,
                           checkpoint_every=10**6, integrator=INTEGRATOR, compile=True)
    cfg.rbf = dataclasses.replace(cfg.rbf, centers=list(grid))
    first = train(cfg, progress=False, max_env_steps=20).seconds
    result = train(cfg, progress=False)
    return result.lane_steps / result.seconds, first


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=10, help="trials per lane at each point")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--plot", default=None, metavar="PNG", help="write the two curves to this file")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    by_lanes, by_grid = [], []
    print(f"{'lanes':>6} {'grid':>8} {'lane-steps/s':>13} {'first call':>11}")
    for lanes in LANES:
        r, first = rate(lanes, (34, 31), args.trials)
        by_lanes.append(r)
        print(f"{lanes:>6} {'34x31':>8} {r:>13.0f} {first:>9.1f} s", flush=True)
    for grid in GRIDS:
        r, first = rate(20, grid, args.trials)
        by_grid.append(r)
        print(f"{20:>6} {f'{grid[0]}x{grid[1]}':>8} {r:>13.0f} {first:>9.1f} s", flush=True)
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.8))
        a.loglog(LANES, by_lanes, "o-")
        a.set(xlabel="lanes (runs trained together)", ylabel="lane-steps / s", title="34 x 31 units")
        units = [g[0] * g[1] for g in GRIDS]
        b.loglog(units, by_grid, "o-")
        b.set(xlabel="RBF units", ylabel="lane-steps / s", title="20 lanes")
        for ax in (a, b):
            ax.grid(True, which="both", alpha=0.3)
        fig.suptitle("CACLA on the pendulum, native Dormand-Prince, compiled step, one thread")
        fig.tight_layout()
        fig.savefig(args.plot, dpi=110)
        print(f"wrote {args.plot}")


if __name__ == "__main__":
    main()
