"""A system written only in torch against the native pendulum: lane-steps per second, in one process.

CACLA on ``examples/custom_system.py``'s spring–mass (no C closed loop: the default Dormand–Prince
in torch, which a run of ``AUTO_COMPILE_TRIALS`` trials or more compiles by itself) and on the
pendulum with Table 1's native Dormand–Prince, both at ``--runs`` lanes with the step compiled,
one thread; the first call (compiles) is timed apart, then the fastest of ``--repeats`` whole runs
is taken (a run of a few seconds or less can catch a one-off cost) and the ratio printed:

    python benchmarks/bench_custom_system.py [--runs 20] [--trials 60] [--repeats 3]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from safe_rl.integration.integrator import IntegratorConfig
from safe_rl.training import ExperimentConfig, train
from safe_rl.training.loop import AUTO_COMPILE_TRIALS

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "examples"))
import custom_system  # noqa: E402  (registers "spring_mass")


def rate(cfg: ExperimentConfig, repeats: int) -> tuple[float, float, float]:
    """``(lane-steps/s, first-call seconds, busy share)`` of the fastest of ``repeats`` runs: the
    busy share is the lane-steps over the batched steps times the lanes (a lane that has finished
    its trials waits for the others)."""
    first = train(cfg, progress=False, max_env_steps=20).seconds
    result = min((train(cfg, progress=False) for _ in range(repeats)), key=lambda r: r.seconds)
    return result.lane_steps / result.seconds, first, result.lane_steps / (result.env_steps * cfg.runs)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--trials", type=int, default=60, help=f"(>= {AUTO_COMPILE_TRIALS} compiles the torch interval)")
    parser.add_argument("--repeats", type=int, default=3, help="whole runs of each, the fastest taken")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    spring = custom_system.spring_mass_experiment(args.runs, args.trials, compile=True)
    pendulum = ExperimentConfig(name="pendulum", algorithm="cacla", runs=args.runs, trials=args.trials,
                                seed=0, checkpoint_every=10**9, compile=True,
                                integrator=IntegratorConfig(method="dopri5", rtol=1e-6, atol=1e-9, native=True))
    spring_rate, spring_first, spring_busy = rate(spring, args.repeats)
    pendulum_rate, pendulum_first, pendulum_busy = rate(pendulum, args.repeats)
    print(f"spring_mass (torch only), {args.runs} lanes: {spring_rate:9.0f} lane-steps/s (first call {spring_first:.1f} s; "
          f"lanes busy {spring_busy:.0%} of the batched steps)")
    print(f"pendulum (native),        {args.runs} lanes: {pendulum_rate:9.0f} lane-steps/s (first call {pendulum_first:.1f} s; "
          f"lanes busy {pendulum_busy:.0%} of the batched steps)")
    print(f"ratio: {spring_rate / pendulum_rate:.2f}x the native pendulum's lane-steps/s, "
          f"{(spring_rate / spring_busy) / (pendulum_rate / pendulum_busy):.2f}x its batched steps/s (one thread)")


if __name__ == "__main__":
    main()
