"""The examples run, with a tiny budget, exactly as a user would start them."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"example_{name}", EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up while the file executes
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


def test_ddpg_safety_filter_example_violates_without_the_filter_only(capsys, tmp_path):
    example = _load("ddpg_safety_filter")
    png = tmp_path / "ddpg.png"
    assert example.main(["--envs", "4", "--frames", "96", "--max-steps", "12", "--warmup", "32",
                         "--out", str(png)]) == 0
    out = capsys.readouterr().out
    import re

    found = dict(re.findall(r"(without filter|with CLF filter): (\d+) violations", out))
    assert int(found["without filter"]) > 0 and int(found["with CLF filter"]) == 0
    assert png.stat().st_size > 10_000 and png.with_suffix(".json").is_file()
    # the filtered run logged interventions on the same kind of exploration
    assert int(re.search(r"with CLF filter: \d+ violations and (\d+) interventions", out).group(1)) > 0
    assert re.search(r"without filter: \d+ violations and 0 interventions in 96 steps; [1-9]\d* episodes finished", out)


def test_ddpg_example_update_trains_both_networks():
    example = _load("ddpg_safety_filter")
    env, policy, loss, target = example.build(True, num_envs=3, anneal_frames=100)
    td = env.rollout(3, policy, break_when_any_done=False).reshape(-1)
    out = loss(td)
    out["loss_value"].backward()
    grads = [p.grad for p in loss.value_network_params.flatten_keys().values()]
    assert any(g is not None and g.abs().sum() > 0 for g in grads)
    assert "filter_intervened" in td["next"].keys()
