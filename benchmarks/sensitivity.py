"""Measure how an unstated choice moves an experiment's result.

Runs one experiment config with fewer runs/trials and any dotted overrides, once per value, and
prints the last-trial end-time and the mean over the last 10 % of trials:

    python benchmarks/sensitivity.py configs/sarsa1.yaml --runs 10 --trials 300 \\
        --vary sarsa.tie_break=random,first
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np
import torch

from safe_rl.training import load_experiment, train


def override(cfg, dotted: str, raw: str):
    """``cfg`` with ``a.b = value`` (value parsed as int, float, bool or string)."""
    value: object = raw
    for cast in (int, float):
        try:
            value = cast(raw)
            break
        except ValueError:
            pass
    if raw in ("true", "false"):
        value = raw == "true"
    head, _, rest = dotted.partition(".")
    if not rest:
        return dataclasses.replace(cfg, **{head: value})
    return dataclasses.replace(cfg, **{head: override(getattr(cfg, head), rest, raw)})


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("config")
    p.add_argument("--runs", type=int, default=10)
    p.add_argument("--trials", type=int, default=300)
    p.add_argument("--vary", required=True, help="key=v1,v2,... (dotted key)")
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    base = dataclasses.replace(load_experiment(args.config), runs=args.runs, trials=args.trials,
                               checkpoint_every=10**6)
    key, _, values = args.vary.partition("=")
    for raw in values.split(","):
        cfg = override(base, key, raw)
        cfg.validate()
        t0 = time.perf_counter()
        rec = train(cfg, progress=False).records
        e = rec.end_time.numpy()
        tail = e[:, -max(1, args.trials // 10):]
        print(f"{cfg.name} {key}={raw}: last trial {np.nanmean(e[:, -1]):.2f} ± {np.nanstd(e[:, -1]):.2f} s, "
              f"last 10% {np.nanmean(tail):.2f} s, first 10% {np.nanmean(e[:, :max(1, args.trials // 10)]):.2f} s, "
              f"violations {int(rec.violations.sum())} ({time.perf_counter() - t0:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
