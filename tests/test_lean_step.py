"""LeanStep: the training loop's env step and partial reset, bitwise those of TorchRL."""

from __future__ import annotations

import pytest
import torch
from torchrl.envs import StepCounter

from safe_rl import make_env
from safe_rl.envs.lean_step import LeanStep
from safe_rl.integration.integrator import IntegratorConfig

NATIVE = IntegratorConfig(method="rk4", native=True)


def _same(a, b) -> None:
    keys_a = set(a.keys(include_nested=True, leaves_only=True))
    assert keys_a == set(b.keys(include_nested=True, leaves_only=True))
    for key in keys_a:
        x, y = a.get(key), b.get(key)
        assert x.dtype == y.dtype and x.shape == y.shape, key
        if x.dtype.is_floating_point:
            x, y = x.nan_to_num(-7.0), y.nan_to_num(-7.0)
        assert torch.equal(x, y), key


def _actions(kind: str, n: int, gen: torch.Generator) -> torch.Tensor:
    if kind == "discrete":  # includes out-of-range indices (mapped to NaN, then the fallback)
        return torch.randint(-1, 4, (n,), generator=gen)
    a = torch.rand(n, 1, generator=gen, dtype=torch.float64) * 0.6 - 0.1
    a[0], a[1], a[2] = float("nan"), float("inf"), -1.0  # corrected, never passed on
    return a


@pytest.mark.parametrize("kind", ["continuous", "discrete", "per-lane table"])
def test_lean_step_and_reset_equal_torchrl(kind):
    n = 6
    values = None
    if kind == "discrete":
        values = [0.0225, 0.1125, 0.225]
    elif kind == "per-lane table":
        values = torch.linspace(0.02, 0.4, n * 3, dtype=torch.float64).reshape(n, 3)
    env = make_env("pendulum", num_envs=n, integrator=NATIVE, discrete_values=values)
    lean = LeanStep.for_env(env)
    assert lean is not None
    gen = torch.Generator().manual_seed(3)
    root = env.reset()
    for i in range(40):
        root.set("action", _actions("continuous" if kind == "continuous" else "discrete", n, gen))
        ours, theirs = lean(root.clone(False)), env.step(root.clone(False))
        _same(ours, theirs)
        nxt = theirs.get("next").exclude("reward", "done", "terminated", "truncated")
        nxt.set("action", root.get("action"))
        done = torch.rand(n, generator=gen) < 0.3  # partial resets of random lanes
        if i % 7 == 3:
            done[:] = True
        if done.any():
            _same(lean.reset(nxt.clone(False), done), env.reset(nxt.clone(False).set("_reset", done.unsqueeze(-1))))
            root = env.reset(nxt.set("_reset", done.unsqueeze(-1)))
        else:
            root = nxt


def test_other_stacks_keep_env_step():
    assert LeanStep.for_env(make_env("pendulum", num_envs=2, action="torque", safety_filter=0.5)) is None
    env = make_env("pendulum", num_envs=2)
    env.append_transform(StepCounter())
    assert LeanStep.for_env(env) is None
    assert LeanStep.for_env(make_env("pendulum", num_envs=2).base_env) is None
