"""The batched TorchRL env: specs, resets, rewards, termination, truncation, seeding."""

from __future__ import annotations

import math

import pytest
import torch
from torchrl.envs import ParallelEnv, SerialEnv
from torchrl.envs.utils import check_env_specs

import safe_rl
from safe_rl.envs import CLFEnv
from safe_rl.systems import Pendulum

U_MAX = 0.225


def _full(n, value):
    return torch.full((n, 1), value, dtype=torch.float64)


def test_specs_and_rollout():
    env = CLFEnv(Pendulum(), num_envs=3)
    check_env_specs(env)
    td = env.rollout(5)
    assert td.batch_size == (3, 5)
    assert (td["next", "reward"] == -1).all()
    assert torch.allclose(td["next", "time"][0, :, 0], torch.arange(1, 6, dtype=torch.float64) * 0.25)


def test_terminates_in_goal_with_subinterval_end_time():
    env = CLFEnv(Pendulum(), num_envs=1)
    td = env.reset()
    for _ in range(200):
        nxt = env.step(td.set("action", _full(1, U_MAX)))["next"]
        if nxt["done"].any():
            break
        td = nxt
    assert nxt["terminated"].all() and not nxt["truncated"].any()
    end = float(nxt["time"])
    assert 18.9 < end < 19.2
    assert end % 0.25 != 0  # located inside the interval, not rounded to it
    assert float(Pendulum().goal_event(nxt["observation"])) == pytest.approx(0.0, abs=1e-9)


def test_truncation_at_the_step_limit():
    env = CLFEnv(Pendulum(), num_envs=2, max_steps=8)
    td = env.reset()
    flags = []
    for _ in range(8):
        td = env.step(td.set("action", _full(2, 0.05)))["next"]
        flags.append(bool(td["truncated"].all()))
    assert flags == [False] * 7 + [True]
    assert not td["terminated"].any() and td["done"].all()
    assert td["time"][0].item() == pytest.approx(2.0)


def test_partial_reset_keeps_other_lanes():
    env = CLFEnv(Pendulum(), num_envs=3)
    td = env.reset()
    for _ in range(4):
        td = env.step(td.set("action", _full(3, U_MAX)))["next"]
    before = td["observation"].clone()
    td.set("_reset", torch.tensor([[False], [True], [False]]))
    out = env.reset(td)
    assert torch.equal(out["observation"][0], before[0]) and torch.equal(out["observation"][2], before[2])
    assert torch.equal(out["observation"][1], Pendulum().start_state(1)[0])
    assert out["time"][1].item() == 0.0 and out["time"][0].item() == 1.0


def test_same_seed_same_rollout_under_random_actions():
    def run(seed):
        env = safe_rl.make_env("pendulum", num_envs=4)
        env.set_seed(seed)
        torch.manual_seed(seed)
        return env.rollout(12)  # random actions from the (unbounded) action spec

    a, b = run(7), run(7)
    assert torch.equal(a["next", "observation"], b["next", "observation"])
    assert torch.equal(a["action"], b["action"])


@pytest.mark.parametrize("kwargs, name", [({"num_envs": 0}, "num_envs"), ({"num_envs": 1.5}, "num_envs"),
                                          ({"max_steps": 0}, "max_steps"), ({"dtype": torch.int64}, "dtype")])
def test_bad_arguments(kwargs, name):
    with pytest.raises(ValueError, match=name):
        CLFEnv(Pendulum(), **kwargs)


def test_bad_dt_names_dt():
    p = Pendulum()
    p.decision_interval = 0.0
    with pytest.raises(ValueError, match="dt"):
        CLFEnv(p)


def test_wrong_action_shape_is_an_error():
    env = CLFEnv(Pendulum(), num_envs=2)
    td = env.reset()
    with pytest.raises((RuntimeError, ValueError)):
        env.step(td.set("action", torch.ones(2, 3, dtype=torch.float64)))


@pytest.mark.parametrize("batched", [SerialEnv, pytest.param(ParallelEnv, marks=pytest.mark.slow)])
def test_inside_serial_and_parallel(batched):
    env = batched(2, lambda: safe_rl.make_env("pendulum", num_envs=2))
    try:
        check_env_specs(env)
        td = env.rollout(3)
        assert td.batch_size == (2, 2, 3)
        assert not td["next", "lyapunov_violation"].any()
    finally:
        env.close()


def test_device_argument_reaches_every_tensor():
    env = safe_rl.make_env("pendulum", num_envs=2, device="cpu")
    td = env.rollout(2)
    assert all(v.device.type == "cpu" for v in td.values(True, True))
    assert env.base_env.dtype == torch.float64 and td["observation"].dtype == torch.float64


def test_make_env_rejects_kwargs_with_an_instance():
    with pytest.raises(ValueError, match="system keyword"):
        safe_rl.make_env(Pendulum(), u_max=0.1)
    assert math.isclose(safe_rl.make_env("pendulum", u_max=0.2).base_env.system.params.u_max, 0.2)
