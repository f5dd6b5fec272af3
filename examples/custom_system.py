"""Bring your own CLF-constrained system: one file, nothing in the package touched.

A mass on a spring with friction, ``ẍ = −k·x − c·ẋ + u``, ``|u| ≤ u_max``, must come to rest.
Its energy ``L = ½(k·x² + ẋ²)`` is a CLF: ``L̇ = −c·ẋ² + ẋ·u``. The base controllers inject
damping, ``κ(x, w) = −sat(w·ẋ)``, so ``L̇ = −c·ẋ² − ẋ·sat(w·ẋ) ≤ 0`` for every ``w > 0``; the
agent picks the gain ``w`` every 0.1 s. Too little damping rings for long, too much (saturated)
damping barely differs from a bang on the velocity's sign; CACLA finds the gains in between.

What a system provides (``safe_rl.ControlAffineSystem``): ``f``, ``g``, torque bounds,
``lyapunov`` and its gradient, ``goal_event``, ``controller(x, w)`` with ``param_low`` /
``param_high``, ``start_state``, and ``feature_box`` (the box the RBF grid covers). One
``register_system`` line makes it available by name to ``make_env``, the transforms, the
training loop and YAML configs.

    python examples/custom_system.py                 # 8 runs x 150 trials, a minute or two
    python examples/custom_system.py --trials 20 --runs 2
"""

from __future__ import annotations

import argparse
import sys

import torch

import safe_rl
from safe_rl.training import ExperimentConfig, train
from safe_rl.training.config import CaclaConfig, RBFConfig
from safe_rl.integration.integrator import IntegratorConfig


class SpringMass(safe_rl.ControlAffineSystem):
    """``ẍ = −k·x − c·ẋ + u`` with damping-injection base controllers ``−sat(w·ẋ)``."""

    state_names = ("x", "x_dot")
    periods = (None, None)
    decision_interval = 0.1
    max_steps = 600  # 60 s
    param_unit = 1.0
    feature_box = ((-1.6, 1.6), (-1.6, 1.6))  # L never grows, so |x|, |ẋ| stay below √(2·L(x0))

    def __init__(self, stiffness: float = 1.0, friction: float = 0.05, u_max: float = 0.5,
                 goal_radius: float = 0.05) -> None:
        if not (stiffness > 0 and friction >= 0 and u_max > 0 and goal_radius > 0):
            raise ValueError("need stiffness > 0, friction >= 0, u_max > 0 and goal_radius > 0")
        self.k, self.c, self.u_max, self.goal_radius = stiffness, friction, u_max, goal_radius

    def f(self, x):
        return torch.stack((x[..., 1], -self.k * x[..., 0] - self.c * x[..., 1]), -1)

    def g(self, x):
        return torch.stack((torch.zeros_like(x[..., 0]), torch.ones_like(x[..., 0])), -1).unsqueeze(-1)

    @property
    def control_low(self):
        return torch.tensor([-self.u_max], dtype=torch.float64)

    @property
    def control_high(self):
        return torch.tensor([self.u_max], dtype=torch.float64)

    def lyapunov(self, x):
        return 0.5 * (self.k * x[..., 0] ** 2 + x[..., 1] ** 2)

    def lyapunov_grad(self, x):
        return torch.stack((self.k * x[..., 0], x[..., 1]), -1)

    def goal_event(self, x):
        return x[..., 0] ** 2 + x[..., 1] ** 2 - self.goal_radius**2

    @property
    def param_low(self):
        return 0.1

    @property
    def param_high(self):
        return 10.0

    def controller(self, x, w):
        return (-w * x[..., 1:2]).clamp(-self.u_max, self.u_max)

    def start_state(self, batch, *, dtype=torch.float64, device="cpu"):
        x = torch.zeros(batch, 2, dtype=dtype, device=device)
        x[:, 0] = 1.5
        return x


safe_rl.register_system("spring_mass", SpringMass)


def spring_mass_experiment(runs: int, trials: int, *, seed: int = 0, compile: bool = False) -> ExperimentConfig:
    """CACLA on the spring–mass: ``runs`` lanes of ``trials`` trials. The integrator is the default
    Dormand–Prince in torch (CLF-aware; no C closed loop here); with ``compile=True`` the training
    step is compiled, and a run of 50 trials or more then compiles the torch interval too."""
    return ExperimentConfig(
        name="spring_mass", algorithm="cacla", system="spring_mass", runs=runs, trials=trials,
        gamma=0.9, seed=seed, checkpoint_every=10**9, compile=compile,
        rbf=RBFConfig(centers=[15, 15]),
        cacla=CaclaConfig(sigma_start=1.0, actor_init=1.0),
        integrator=IntegratorConfig(),
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", type=int, default=8)
    parser.add_argument("--trials", type=int, default=150)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)

    cfg = spring_mass_experiment(args.runs, args.trials, seed=args.seed)
    result = train(cfg, progress=not args.no_progress)
    rec = result.records
    k = max(1, min(10, args.trials // 5))
    first, last = float(rec.end_time[:, :k].nanmean()), float(rec.end_time[:, -k:].nanmean())
    print(f"spring_mass, CACLA, {args.runs} runs x {args.trials} trials in {result.seconds:.1f} s")
    print(f"mean end-time, first {k} trials: {first:.3f} s; last {k}: {last:.3f} s")
    print(f"violations: {int(rec.violations.sum())}, corrections: {int(rec.corrections.sum())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
