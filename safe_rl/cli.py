"""The ``safe-rl`` command line."""

from __future__ import annotations

import argparse
import json
import sys


def _evaluate(args: argparse.Namespace) -> int:
    from safe_rl.evaluation import plot_rollout, rollout_constant
    from safe_rl.integration.integrator import IntegratorConfig

    cfg = IntegratorConfig(method=args.integrator, rtol=args.rtol, atol=args.atol, substeps=args.substeps)
    summary = rollout_constant(args.system, args.w, integrator=cfg)
    if args.plot:
        plot_rollout(summary, args.plot)
    if args.json:
        print(json.dumps(summary.as_dict()))
    else:
        end = "truncated" if summary.truncated else f"{summary.end_time:.4f} s"
        print(f"system        {summary.system}")
        print(f"w             {summary.w:g} (applied {summary.applied_w:g})")
        print(f"end_time      {end}")
        print(f"steps         {summary.steps}")
        print(f"min_lyapunov  {summary.min_lyapunov:.6g}")
        print(f"violations    {summary.violations}")
        print(f"corrections   {summary.corrections}")
        if args.plot:
            print(f"plot          {args.plot}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (exposed for the docs and the tests)."""
    from safe_rl.systems import SYSTEMS

    parser = argparse.ArgumentParser(prog="safe-rl", description="Safe RL with control Lyapunov functions.")
    sub = parser.add_subparsers(dest="command", required=True)
    ev = sub.add_parser("evaluate", help="roll out a constant-parameter base controller from the start state")
    ev.add_argument("--system", default="pendulum", choices=sorted(SYSTEMS))
    ev.add_argument("--w", type=float, required=True, help="controller parameter the agent sends every step")
    ev.add_argument("--integrator", default="dopri5", choices=("dopri5", "rk4"))
    ev.add_argument("--rtol", type=float, default=1e-6, help="dopri5 relative tolerance")
    ev.add_argument("--atol", type=float, default=1e-9, help="dopri5 absolute tolerance")
    ev.add_argument("--substeps", type=int, default=40, help="rk4 steps per decision interval")
    ev.add_argument("--json", action="store_true", help="print one JSON object")
    ev.add_argument("--plot", metavar="PNG", help="write θ(t), θ̇(t), u(t), L(t) to this file")
    ev.set_defaults(func=_evaluate)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the console script; returns the exit status."""
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ValueError as err:
        print(f"safe-rl: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
