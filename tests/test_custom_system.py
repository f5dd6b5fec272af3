"""A CLF-constrained system written outside the package trains through the shared loop."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from safe_rl import ControlAffineSystem, make_env, register_system
from safe_rl.training import ExperimentConfig, train


class Cart1D(ControlAffineSystem):
    """ẋ = u, |u| ≤ 1, L = ½x², goal |x| ≤ 0.05; κ(x, w) = −clip(w·x, ±1) descends on L."""

    state_names = ("x",)
    periods = (None,)
    decision_interval = 0.25
    max_steps = 200
    param_unit = 1.0
    feature_box = ((-2.0, 2.0),)

    def f(self, x):
        return torch.zeros_like(x)

    def g(self, x):
        return torch.ones_like(x).unsqueeze(-1)

    @property
    def control_low(self):
        return torch.tensor([-1.0], dtype=torch.float64)

    @property
    def control_high(self):
        return torch.tensor([1.0], dtype=torch.float64)

    def lyapunov(self, x):
        return 0.5 * x[..., 0] ** 2

    def lyapunov_grad(self, x):
        return x.clone()

    def goal_event(self, x):
        return x[..., 0] ** 2 - 0.05**2

    @property
    def param_low(self):
        return 0.1

    @property
    def param_high(self):
        return 4.0

    def controller(self, x, w):
        return (-w * x).clamp(-1.0, 1.0)

    def start_state(self, batch, *, dtype=torch.float64, device="cpu"):
        return torch.full((batch, 1), 1.5, dtype=dtype, device=device)


register_system("cart1d-test", Cart1D)


def test_custom_system_env_is_safe_under_any_action():
    env = make_env("cart1d-test", num_envs=3)
    td = env.reset()
    td["action"] = torch.tensor([[float("nan")], [-5.0], [100.0]], dtype=torch.float64)
    out = env.step(td)["next"]
    assert out["action_corrected"].all() and not out["lyapunov_violation"].any()
    assert (out["lyapunov_decrease"] > 0).all()


@pytest.mark.parametrize("algorithm", ["cacla", "sarsa"])
def test_custom_system_trains_through_the_shared_loop(algorithm):
    cfg = ExperimentConfig(name="cart", algorithm=algorithm, system="cart1d-test", runs=4, trials=30, seed=1,
                           checkpoint_every=10**6)
    cfg = dataclasses.replace(cfg, rbf=dataclasses.replace(cfg.rbf, centers=[21]))
    cfg.integrator = dataclasses.replace(cfg.integrator, method="rk4", substeps=5, chunk=5, compile=False)
    cfg.cacla = dataclasses.replace(cfg.cacla, actor_init=0.3, sigma_start=1.0)
    cfg.sarsa = dataclasses.replace(cfg.sarsa, values=[0.3, 3.0])
    rec = train(cfg, progress=False).records
    assert (rec.violations == 0).all() and not rec.truncated.any()
    first, last = rec.end_time[:, :5].mean(), rec.end_time[:, -5:].mean()
    assert last < first  # a larger gain reaches the goal sooner, and the learner finds it
