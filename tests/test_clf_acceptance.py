"""CLF-aware integration: a step of a closed loop that descends by construction cannot let ``L`` rise.

Claims under test:

* the integrators (torch and native, dopri5 and RK4) accept a step only within
  ``descent_allowance``: from pendulum states just above the top energy (the band where the
  dissipation law is stiff), with ``w`` at the family's low end, 0 lane-steps rise past the audit's
  tolerance — under the env's default integrator, every other backend, every shipped config's
  integrator and the loosest tolerances the config accepts; the same from random states of every
  system's level set;
* the torch and native kernels take the same decisions (equal to rounding, the same lanes ended);
* a closed loop that claims to descend and does not ends its lanes non-finite (flagged), never
  a silent rise; one that does not claim it (raw torques) is integrated as it is;
* the slack is tied to the audit's tolerance (half of it under ``make_env``, never more).
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from test_adversarial import _level_set_states

import safe_rl
from safe_rl.integration import Integrator
from safe_rl.integration.clf import descent_allowance
from safe_rl.integration.dopri5 import integrate_dopri5
from safe_rl.integration.integrator import IntegratorConfig
from safe_rl.integration.native import NativeDopri5, NativeRK4
from safe_rl.integration.rk4 import integrate_rk4
from safe_rl.systems import Pendulum
from safe_rl.systems.torque_filter import RawTorque
from safe_rl.training.config import load_experiment

F64 = torch.float64
ROOT = Path(__file__).resolve().parents[1]
INTEGRATORS = {
    "default": None,  # make_env's own
    "native-dopri5": IntegratorConfig(native=True),
    "loosest-dopri5": IntegratorConfig(rtol=1e-3, atol=1e-3),
    "loosest-native-dopri5": IntegratorConfig(rtol=1e-3, atol=1e-3, native=True),
    "native-rk4x40": IntegratorConfig(method="rk4", substeps=40, chunk=40, native=True),
    "eager-rk4x40": IntegratorConfig(method="rk4", substeps=40, chunk=40),
}


def g2_band(p: Pendulum, n: int, seed: int, width: float = 0.05) -> torch.Tensor:
    """States with ``M_top < M ≤ (1 + width)·M_top``, every angle, both directions."""
    gen = torch.Generator().manual_seed(seed)
    theta = (2 * torch.rand(n, generator=gen, dtype=F64) - 1) * math.pi
    energy = p.energy_top * (1 + width * torch.rand(n, generator=gen, dtype=F64))
    rate = torch.sqrt(2 * (energy - p.energy(torch.stack((theta, torch.zeros_like(theta)), -1))))
    sign = torch.where(torch.rand(n, generator=gen) < 0.5, -1.0, 1.0).to(F64)
    return torch.stack((theta, sign * rate), -1)


def _step_rises(env, x: torch.Tensor, w: float) -> tuple[int, int, float]:
    """``(flagged lane-steps, non-finite ends, largest rise over the allowance's base)`` of one step."""
    td = env.reset()
    td["observation"] = x
    td["action"] = torch.full((len(x), 1), w, dtype=F64)
    out = env.step(td)["next"]
    rise = (out["lyapunov"] - out["lyapunov_before"].clamp_min(0.0)).nan_to_num(nan=-math.inf).max().item()
    ended = int((~torch.isfinite(out["observation"]).all(-1)).sum())
    return int(out["lyapunov_violation"].sum()), ended, rise


def _shipped_pendulum_integrators() -> dict[str, IntegratorConfig]:
    found = {}
    for path in sorted((ROOT / "configs").glob("*.yaml")):
        if path.name == "table1.yaml":  # a suite of the sarsa/cacla configs, read there
            continue
        config = load_experiment(path)
        if config.system == "pendulum":
            found[path.name] = config.integrator
    return found


@pytest.mark.parametrize("name", list(INTEGRATORS) + list(_shipped_pendulum_integrators()))
def test_no_rise_from_the_stiff_band_above_the_top_energy(name):
    """Under the plain error control such lane-steps rise past the tolerance (the test below)."""
    integrator = INTEGRATORS.get(name) or _shipped_pendulum_integrators().get(name)
    env = safe_rl.make_env("pendulum", num_envs=2048, integrator=integrator)
    p = env.base_env.system
    for seed, w in ((0, p.param_low), (1, p.param_low), (2, 0.5 * (p.param_low + p.param_high))):
        flagged, ended, rise = _step_rises(env, g2_band(p, 2048, seed), w)
        assert (flagged, ended) == (0, 0), (name, seed)
        assert rise <= 0.5 * 5e-5  # within the slack make_env sets: half the audit's tolerance


@pytest.mark.parametrize("system", ["pendulum", "double_integrator", "cart_pole"])
@pytest.mark.parametrize("integrator", ["default", "loosest-dopri5", "eager-rk4x40"])
def test_no_rise_from_the_level_set_whatever_the_integrator(system, integrator):
    lanes = 256 if system != "cart_pole" else 64
    env = safe_rl.make_env(system, num_envs=lanes, integrator=INTEGRATORS[integrator])
    s = env.base_env.system
    gen = torch.Generator().manual_seed(7)
    for w in (s.param_low, s.param_high):
        flagged, ended, _ = _step_rises(env, _level_set_states(env, lanes, gen), w)
        assert (flagged, ended) == (0, 0), w


def _pendulum_kernels(method: str, slack: float):
    p = Pendulum()
    if method == "dopri5":
        def torch_fn(x, q):
            return integrate_dopri5(p.closed_loop_prepared, x, q, 0.25, event=p.goal_event, rtol=1e-3, atol=1e-3,
                                    lyapunov=p.lyapunov, slack=slack)
        return p, torch_fn, NativeDopri5(p.native_system(), 0.25, rtol=1e-3, atol=1e-3, slack=slack)

    def torch_rk4(x, q):
        return integrate_rk4(p.closed_loop_prepared, x, q, 0.25, event=p.goal_event, substeps=8, chunk=8,
                             lyapunov=p.lyapunov, slack=slack)
    return p, torch_rk4, NativeRK4(p.native_system(), 0.25, 8, slack=slack)


@pytest.mark.parametrize("method", ["dopri5", "rk4"])
@pytest.mark.parametrize("slack", [2.5e-5, 0.0])
def test_torch_and_native_take_the_same_decisions(method, slack):
    """Loose tolerances (dopri5) and coarse steps (RK4 × 8, refined up to × 128) on the stiff band:
    the acceptance decides, and both kernels decide alike."""
    p, torch_fn, native = _pendulum_kernels(method, slack)
    x = g2_band(p, 512, seed=3)
    q = p.prepare_param(torch.full((512, 1), p.param_low, dtype=F64))
    a, b = torch_fn(x, q), native(x, q)
    ended_a, ended_b = torch.isnan(a.x).any(-1), torch.isnan(b.x).any(-1)
    assert torch.equal(ended_a, ended_b) and torch.equal(a.hit, b.hit)
    assert torch.allclose(a.x[~ended_a], b.x[~ended_b], atol=1e-9, rtol=0)
    assert torch.allclose(a.hit_time, b.hit_time, atol=1e-9, rtol=0)
    # every lane that ends finite ends within its allowance: a rise is an ended lane, never a silent one
    for out in (a, b):
        fine = ~torch.isnan(out.x).any(-1)
        allowed = descent_allowance(p.lyapunov(x), slack, out.hit_time, 0.25)
        assert bool((p.lyapunov(out.x)[fine] <= allowed[fine]).all())


def test_without_the_acceptance_the_same_kernels_let_L_rise():
    """The check above is not vacuous: the same inputs with the acceptance off do rise."""
    p = Pendulum()
    x = g2_band(p, 512, seed=3)
    q = p.prepare_param(torch.full((512, 1), p.param_low, dtype=F64))
    plain = integrate_dopri5(p.closed_loop_prepared, x, q, 0.25, event=p.goal_event, rtol=1e-3, atol=1e-3)
    native = NativeDopri5(p.native_system(), 0.25, rtol=1e-3, atol=1e-3)(x, q)
    for out in (plain, native):
        rise = p.lyapunov(out.x) - p.lyapunov(x).clamp_min(0.0)
        assert int((rise > 5e-5).sum()) > 0


class ClaimsToDescend(RawTorque):
    """Raw torques that claim to descend: a user system whose controller family is broken."""

    descends = True


@pytest.mark.parametrize("method", ["dopri5", "rk4"])
def test_a_closed_loop_that_claims_to_descend_and_does_not_ends_its_lanes_flagged(method):
    system = ClaimsToDescend(Pendulum())
    integrator = IntegratorConfig(method=method, substeps=40, chunk=40)
    env = safe_rl.make_env(system, num_envs=4, integrator=integrator)
    td = env.reset()
    td["observation"] = torch.tensor([[2.0, 0.5], [-2.0, -0.5], [2.5, 0.3], [-1.5, -0.4]], dtype=F64)  # L > 0
    td["action"] = -torch.sign(td["observation"][:, 1:]) * 5.0  # braking against the motion: L rises
    out = env.step(td)["next"]
    assert bool(out["lyapunov_violation"].all())
    assert not bool(torch.isfinite(out["observation"]).any())


def test_raw_torques_are_integrated_as_they_are():
    env = safe_rl.make_env("pendulum", num_envs=1, action="torque")
    assert env.base_env.integrator.lyapunov is None
    td = env.reset()
    td["observation"] = torch.tensor([[2.0, 0.5]], dtype=F64)  # L > 0
    td["action"] = torch.tensor([[-5.0]], dtype=F64)  # brakes: L rises, flagged, the state finite
    out = env.step(td)["next"]
    assert bool(out["lyapunov_violation"].all()) and bool(torch.isfinite(out["observation"]).all())


def test_the_slack_is_tied_to_the_audit_tolerance():
    env = safe_rl.make_env("pendulum", tolerance=1e-4)
    assert env.base_env.integrator.slack == 5e-5
    config = IntegratorConfig(lyapunov_slack=1e-5)
    assert safe_rl.make_env("pendulum", integrator=config).base_env.integrator.slack == 1e-5
    assert config.lyapunov_slack == 1e-5  # the caller's config is not edited
    with pytest.raises(ValueError, match="must not exceed the audit's tolerance"):
        safe_rl.make_env("pendulum", tolerance=1e-5, integrator=IntegratorConfig(lyapunov_slack=2e-5))
    for bad in (-1.0, math.nan, math.inf, True, "0.1"):
        with pytest.raises(ValueError, match="lyapunov_slack"):
            IntegratorConfig(lyapunov_slack=bad).validate()
    p = Pendulum()
    assert Integrator(p.closed_loop, p.goal_event, 0.25).slack is None  # no L given: no acceptance


def test_training_accepts_matlabs_tolerances_and_counts_no_violation(tmp_path):
    """MATLAB's ode45 defaults (rtol 1e-3, atol 1e-6): the plain error control lets L rise there
    (the test above); the acceptance keeps it within its allowance, so training takes them."""
    path = tmp_path / "loose.yaml"
    path.write_text("name: loose\nalgorithm: cacla\nruns: 4\ntrials: 3\nseed: 5\ncompile: false\n"
                    "integrator:\n  method: dopri5\n  rtol: 1.0e-3\n  atol: 1.0e-6\n  native: true\n")
    cfg = load_experiment(path)
    result = safe_rl.training.train(cfg, progress=False)
    assert int(result.records.violations.sum()) == 0
    assert bool(torch.isfinite(torch.as_tensor(result.records.end_time)).all())
