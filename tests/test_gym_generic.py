"""``gymnasium.make("safe_rl/CLF-v0", system=...)``: any registered or import-path system; its defaults documented."""

from __future__ import annotations

import inspect
import re
import shutil
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import safe_rl  # noqa: F401  (registers the ids)
from safe_rl.envs.factory import make_env
from safe_rl.envs.gym_adapter import GymCLFEnv
from safe_rl.gym_registration import GENERIC_ID
from safe_rl.integration.integrator import IntegratorConfig
from safe_rl.systems.registry import SYSTEMS

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.parametrize("system,dim", [("pendulum", 2), ("double_integrator", 2), ("cart_pole", 4)])
def test_the_generic_id_makes_any_registered_system(system, dim):
    env = gym.make(GENERIC_ID, system=system)
    obs, _ = env.reset(seed=0)
    inner = env.unwrapped._env.base_env.system
    assert obs.shape == (dim,) and env.action_space.low[0] == pytest.approx(inner.param_low)
    _, reward, terminated, truncated, info = env.step(env.action_space.high)
    assert reward == -1.0 and not info["lyapunov_violation"] and not (terminated or truncated)


def test_the_generic_id_makes_an_import_path_system_from_the_current_folder(tmp_path, monkeypatch):
    shutil.copy(ROOT / "examples" / "custom_system.py", tmp_path / "gym_spring.py")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", list(sys.path))
    try:
        env = gym.make(GENERIC_ID, system="gym_spring:SpringMass", u_max=0.4)  # constructor keywords pass on
        check_env(env.unwrapped)
        inner = env.unwrapped._env.base_env.system
        assert inner.u_max == 0.4 and inner.state_names == ("x", "x_dot")
        env.reset(seed=0)
        _, _, _, _, info = env.step(np.array([1e9]))  # mapped into the family's range
        assert info["action_corrected"] and info["applied_param"] == pytest.approx(inner.param_high)
    finally:
        SYSTEMS.pop("gym_spring:SpringMass", None)
        SYSTEMS.pop("spring_mass", None)
        sys.modules.pop("gym_spring", None)


def test_the_generic_id_needs_a_system():
    with pytest.raises(ValueError, match=r"safe_rl/CLF-v0 needs system=NAME: a registered system \(.*pendulum"):
        gym.make(GENERIC_ID)
    with pytest.raises(ValueError, match="unknown system"):
        gym.make(GENERIC_ID, system="no_such_system")


def test_the_documented_defaults_are_make_envs_and_the_integrators():
    doc = " ".join(GymCLFEnv.__doc__.split())
    params = inspect.signature(make_env).parameters
    for name in ("action", "safety_filter", "discrete_values", "tolerance", "max_steps", "device", "integrator"):
        assert f"``{name}={params[name].default!r}``" in doc, name
    default = IntegratorConfig()
    assert f"``{default.method}``" in doc
    for name in ("rtol", "atol"):
        stated = float(re.search(rf"``{name}=([0-9.e-]+)``", doc).group(1))
        assert stated == getattr(default, name), name
    env = gym.make("safe_rl/Pendulum-v0")
    assert env.unwrapped._env.base_env.integrator.config.method == default.method  # what the docstring says
    assert "system=" in " ".join(safe_rl.gym_registration.__doc__.split())
