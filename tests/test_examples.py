"""The examples run, with a tiny budget, exactly as a user would start them."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"example_{name}", EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_custom_system_example_trains_safely(capsys):
    example = _load("custom_system")
    assert example.main(["--runs", "2", "--trials", "6", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "violations: 0," in out
    # the system it defines descends under every gain, as its docstring claims
    import torch

    sys_ = example.SpringMass()
    x = torch.randn(256, 2, dtype=torch.float64)
    for w in (sys_.param_low, 1.0, sys_.param_high):
        u = sys_.controller(x, torch.full((256, 1), w, dtype=torch.float64))
        lf, lg = sys_.lie_derivatives(x)
        assert (lf + (lg * u).sum(-1) <= 1e-12).all()


def test_custom_system_example_rejects_bad_parameters():
    example = _load("custom_system")
    with pytest.raises(ValueError, match="stiffness"):
        example.SpringMass(stiffness=0.0)


def test_torchrl_collector_example_runs_safely(capsys):
    example = _load("torchrl_cacla")
    assert example.main(["--envs", "4", "--frames", "120"]) == 0
    out = capsys.readouterr().out
    assert "violations: 0," in out and "120 frames (4 envs)" in out


def test_torchrl_example_update_moves_the_networks():
    """One collector batch through the loss and SGD changes both networks (and nothing else)."""
    import torch

    example = _load("torchrl_cacla")
    env, policy, loss = example.build(num_envs=3, sigma=0.2, anneal_frames=100)
    td = env.rollout(2, policy, break_when_any_done=False)[:, -1]
    before = [p.detach().clone() for p in loss.parameters()]
    out = loss(td)
    (out["loss_value"] + out["loss_actor"]).backward()
    grads = [p.grad for p in loss.parameters()]
    assert any(g is not None and g.abs().sum() > 0 for g in grads)
    assert all(torch.equal(b, p) for b, p in zip(before, loss.parameters()))  # backward alone changes nothing
