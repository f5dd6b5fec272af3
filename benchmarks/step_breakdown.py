"""Where a training step's time goes: timers around each layer of the real loop, one thread.

Runs the shipped config(s) (a lane group if several are named, ``sarsa2+sarsa3``: two blocks of
20 lanes, as ``safe-rl reproduce`` trains SARSA pairs) through ``safe_rl.training``'s own loop (``_Run.step``) and times, per
batched step, the native interval (Dormand–Prince or RK4 as the config says, inside the compiled
graph, as the custom operator calls it), the rest of the compiled graph (its kernels and buffers), entering and leaving the graph
(dynamo, the AOT wrappers), the eager work around it (the step's random numbers, the one device
sync) and the loop's own bookkeeping. The minimum over ``--repeats`` blocks of ``--steps``
steps is printed (the timers add about a microsecond each).

    python benchmarks/step_breakdown.py [cacla] [sarsa2+sarsa3] [--steps 1000] [--repeats 5]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
from torch._inductor.output_code import CompiledFxGraph

import safe_rl.integration.native as native
import safe_rl.training.step as step_module
from safe_rl.training.config import load_experiment
from safe_rl.training.loop import _Run

CONFIGS = Path(__file__).resolve().parent.parent / "configs"


class Timers:
    """Seconds spent in each timed layer, summed."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    def add(self, key: str, seconds: float) -> None:
        self.seconds[key] = self.seconds.get(key, 0.0) + seconds

    def wrap(self, owner, name: str, key: str) -> None:
        """Time every call of ``owner.name`` under ``key``."""
        inner = getattr(owner, name)

        def timed(*args, **kwargs):
            start = time.perf_counter()
            try:
                return inner(*args, **kwargs)
            finally:
                self.add(key, time.perf_counter() - start)

        setattr(owner, name, timed)


def instrument(timers: Timers) -> None:
    """Timers around the interval, the compiled graph's code and the step call (once per process)."""
    timers.wrap(native.NativeRK4, "run", "native")
    timers.wrap(native.NativeDopri5, "run", "native")
    timers.wrap(CompiledFxGraph, "__call__", "inductor")
    timers.wrap(step_module.TrainingStep, "__call__", "call")


def breakdown(timers: Timers, group: str, steps: int, repeats: int) -> dict[str, float]:
    """Microseconds per batched step, by layer (the fastest of ``repeats`` blocks)."""
    configs = [load_experiment(CONFIGS / f"{name}.yaml") for name in group.split("+")]
    run = _Run(configs, "cpu")
    timers.wrap(run.step_fn, "_fn", "graph")  # the compiled step, called from TrainingStep.__call__
    for _ in range(200):  # compile (or load) the step graph, warm the caches
        run.step()
    best = None
    for _ in range(repeats):
        timers.seconds.clear()
        start = time.perf_counter()
        for _ in range(steps):
            run.step()
        total = time.perf_counter() - start
        if best is None or total < best["total"]:
            best = {**timers.seconds, "total": total}
    us = {k: 1e6 * v / steps for k, v in best.items()}
    return {"lanes": run.cfg.runs,
            "native interval (safe_rl::native_interval)": us["native"],
            "the rest of the compiled graph (kernels, buffers)": us["inductor"] - us["native"],
            "entering and leaving the graph (dynamo, AOT wrappers)": us["graph"] - us["inductor"],
            "eager around the graph (random numbers, the one sync)": us["call"] - us["graph"],
            "the loop's bookkeeping (records, trial counters)": us["total"] - us["call"],
            "whole step": us["total"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("groups", nargs="*", default=["cacla", "sarsa2+sarsa3"],
                        help="config names under configs/, '+' joining a lane group")
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(1)
    timers = Timers()
    instrument(timers)
    rows = {g: breakdown(timers, g, args.steps, args.repeats) for g in args.groups}
    print("| part of a step (µs) | " + " | ".join(f"{g}, {r['lanes']} lanes" for g, r in rows.items()) + " |")
    print("| --- |" + " --- |" * len(rows))
    for part in next(iter(rows.values())):
        if part != "lanes":
            print(f"| {part} | " + " | ".join(f"{r[part]:.0f}" for r in rows.values()) + " |")


if __name__ == "__main__":
    main()
