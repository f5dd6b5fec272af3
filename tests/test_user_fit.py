"""What a TorchRL or gymnasium user expects: bounded specs, seeding, gym ids, device errors."""

from __future__ import annotations

import gymnasium as gym
import pytest
import torch
from torchrl.data import Bounded
from torchrl.envs.utils import check_env_specs

import safe_rl


@pytest.mark.parametrize("system", ["pendulum", "double_integrator", "cart_pole"])
@pytest.mark.parametrize("mode", ["parameter", "torque"])
def test_action_specs_are_bounded_by_the_safe_range(system, mode):
    env = safe_rl.make_env(system, num_envs=3, action=mode)
    spec = env.action_spec
    base = env.base_env.system
    assert isinstance(spec, Bounded)
    low, high = (base.param_low, base.param_high)
    if mode == "torque":  # the torque bounds themselves
        inner = base.system
        low, high = float(inner.control_low[0]), float(inner.control_high[0])
    assert torch.all(spec.space.low == low) and torch.all(spec.space.high == high)
    check_env_specs(env)
    td = env.reset()  # still accepted and mapped in: an action far outside the spec
    td["action"] = torch.full((3, 1), 1e9, dtype=torch.float64)
    out = env.step(td)["next"]
    assert bool(out["action_corrected"].all())
    if mode == "parameter":  # safe by construction (raw torques are only audited)
        assert not bool(out["lyapunov_violation"].any())


def test_same_seed_same_random_rollout():
    a, b = safe_rl.make_env("pendulum", num_envs=4), safe_rl.make_env("pendulum", num_envs=4)
    a.set_seed(3)
    ra = a.rollout(5)
    b.set_seed(3)
    rb = b.rollout(5)
    assert torch.equal(ra["action"], rb["action"]) and torch.equal(ra["next", "observation"],
                                                                   rb["next", "observation"])
    b.set_seed(4)
    assert not torch.equal(ra["action"], b.rollout(5)["action"])


def test_gymnasium_num_envs_and_info():
    env = gym.make("safe_rl/Pendulum-v0", num_envs=1)
    env.reset(seed=0)
    _, _, _, _, info = env.step([0.3])
    assert {"applied_param", "lyapunov_violation", "action_corrected"} <= set(info)
    assert info["applied_param"] == pytest.approx(0.3)
    assert env.action_space.low[0] == pytest.approx(0.05 * 0.225)
    with pytest.raises(ValueError, match="one lane"):
        gym.make("safe_rl/Pendulum-v0", num_envs=4)
    filtered = gym.make("safe_rl/Pendulum-v0", action="torque", safety_filter=0.0)
    filtered.reset(seed=0)
    _, _, _, _, info = filtered.step([0.1])
    assert {"filter_intervened", "filter_applied", "filter_infeasible"} <= set(info)


@pytest.mark.skipif(torch.cuda.is_available(), reason="a machine with CUDA serves these devices")
@pytest.mark.parametrize("device,needle", [("cuda", "no CUDA device"), ("cuda:3", "no CUDA device"),
                                           ("gpu7", "not a torch device")])
def test_devices_the_machine_cannot_serve_are_clear_errors(device, needle):
    with pytest.raises(ValueError, match=needle):
        safe_rl.make_env("pendulum", device=device)


def test_a_float32_action_is_applied_in_the_specs_dtype():
    env = safe_rl.make_env("pendulum", num_envs=2)
    td = env.reset()
    td["action"] = torch.full((2, 1), 0.2, dtype=torch.float32)
    out = env.step(td)["next"]
    assert out["applied_param"].dtype == env.action_spec.dtype == torch.float64
    assert out["applied_param"][0, 0].item() == pytest.approx(0.2, rel=1e-7)


@pytest.mark.parametrize("system,kwargs", [("pendulum", {}), ("double_integrator", {}),
                                           ("pendulum", {"action": "torque", "safety_filter": 0.0})])
def test_a_float32_env_end_to_end(system, kwargs):
    """Specs, observations, rewards and actions in float32; a float32 nn.Linear policy plugs in."""
    from tensordict.nn import TensorDictModule
    from torchrl.envs.utils import check_env_specs

    env = safe_rl.make_env(system, num_envs=3, dtype=torch.float32, **kwargs)
    check_env_specs(env)
    assert env.full_action_spec["action"].dtype == torch.float32
    floats = [spec.dtype for spec in env.observation_spec.values(True, True) if spec.dtype.is_floating_point]
    assert floats and set(floats) == {torch.float32}
    policy = TensorDictModule(torch.nn.Linear(env.observation_spec["observation"].shape[-1], 1),
                              ["observation"], ["action"])  # float32 weights, no DoubleToFloat by hand
    rollout = env.rollout(6, policy)
    assert rollout["next", "observation"].dtype == torch.float32 and rollout["next", "reward"].dtype == torch.float32
    assert not rollout["next", "lyapunov_violation"].any()


def test_a_float32_env_integrates_in_float64_and_ends_where_float64_does():
    def end_time(dtype):
        env = safe_rl.make_env("pendulum", num_envs=1, dtype=dtype)
        td = env.reset()
        for _ in range(200):
            td["action"] = torch.full((1, 1), 0.225, dtype=dtype)
            nxt = env.step(td)["next"]
            if nxt["terminated"].any():
                return float(nxt["time"])
            td = nxt
        raise AssertionError("no goal entry")

    # measured: 0.018 ms apart (the float32 rounding of the handed-back state and of the time)
    assert abs(end_time(torch.float32) - end_time(torch.float64)) < 1e-4
    with pytest.raises(ValueError, match="float32 or torch.float64"):
        safe_rl.make_env("pendulum", dtype=torch.float16)
