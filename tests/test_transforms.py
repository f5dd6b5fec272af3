"""LyapunovConstraint and DiscreteParameter along TorchRL's transform contract, and safety."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from torchrl.envs import Compose, ParallelEnv, RewardSum, SerialEnv, StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs

from safe_rl.envs import CLFEnv
from safe_rl.integration.integrator import IntegratorConfig
from safe_rl.systems import Pendulum
from safe_rl.transforms import DiscreteParameter, LyapunovConstraint, sanitize_param

U_MAX = 0.225
P = Pendulum()
LOW, HIGH = P.param_low, P.param_high


def constrained(n=2, *more, integrator=None):
    return TransformedEnv(CLFEnv(P, num_envs=n, integrator=integrator), Compose(LyapunovConstraint(P), *more))


# ---- the contract ------------------------------------------------------------------------------
def test_no_env_sanitizes_on_forward():
    t = LyapunovConstraint(P)
    td = TensorDict(action=torch.tensor([[math.nan], [1e9], [0.1]], dtype=torch.float64), batch_size=[3])
    out = t(td)
    assert out["action"].squeeze(-1).tolist() == pytest.approx([U_MAX, HIGH, 0.1])
    assert out["action_corrected"].squeeze(-1).tolist() == [True, True, False]
    d = DiscreteParameter([0.1, 0.2])
    assert d(TensorDict(action=torch.tensor([1, 0]), batch_size=[2]))["action"].squeeze(-1).tolist() == [0.2, 0.1]


def test_compose_maps_index_then_constrains():
    c = Compose(LyapunovConstraint(P), DiscreteParameter([0.1 * U_MAX, U_MAX]))
    td = TensorDict(action=torch.tensor([1, 0, 7]), batch_size=[3])
    out = c.inv(td)
    assert out["action"].squeeze(-1).tolist() == pytest.approx([U_MAX, 0.1 * U_MAX, U_MAX])
    assert out["action_corrected"].squeeze(-1).tolist() == [False, False, True]


@pytest.mark.parametrize("extra", [(), (DiscreteParameter([0.1 * U_MAX, U_MAX]),)], ids=["continuous", "discrete"])
def test_single_env_specs_alone_and_with_counters(extra):
    check_env_specs(constrained(3, *extra))
    check_env_specs(constrained(3, *extra, StepCounter(), RewardSum()))


# ParallelEnv with the long checks (CI runs them): tests/test_env.py runs one in the full suite
@pytest.mark.parametrize("batched", [SerialEnv, pytest.param(ParallelEnv, marks=pytest.mark.long)])
@pytest.mark.parametrize("discrete", [False, True])
def test_serial_and_parallel(batched, discrete):
    def make():
        extra = (DiscreteParameter([0.5 * U_MAX, U_MAX]),) if discrete else ()
        return constrained(2, *extra, StepCounter())

    env = batched(2, make)
    try:
        check_env_specs(env)
    finally:
        env.close()


def test_transform_outside_a_serial_env():
    env = TransformedEnv(SerialEnv(2, lambda: CLFEnv(P, num_envs=1)), LyapunovConstraint(P))
    try:
        check_env_specs(env)
        td = env.reset()
        td["action"] = torch.full((2, 1, 1), -1.0, dtype=torch.float64)
        out = env.step(td)["next"]
        assert out["action_corrected"].all()
        assert torch.allclose(out["applied_param"], torch.full_like(out["applied_param"], LOW))
    finally:
        env.close()


def test_inverse_never_lets_a_bad_value_through():
    env = constrained(6)
    td = env.reset()
    bad = torch.tensor([[math.nan], [math.inf], [-math.inf], [-0.3], [0.0], [1e300]], dtype=torch.float64)
    out = env.step(td.set("action", bad))["next"]
    applied = out["applied_param"].squeeze(-1).tolist()
    assert applied == pytest.approx([U_MAX, HIGH, LOW, LOW, LOW, HIGH])
    assert out["action_corrected"].all()
    assert not out["lyapunov_violation"].any()
    assert (out["lyapunov_decrease"] >= 0).all()


def test_discrete_out_of_range_index_is_counted():
    env = constrained(3, DiscreteParameter([0.1 * U_MAX, U_MAX]))
    td = env.reset()
    out = env.step(td.set("action", torch.tensor([0, -1, 2])))["next"]
    assert out["action_corrected"].squeeze(-1).tolist() == [False, True, True]
    assert out["applied_param"].squeeze(-1).tolist() == pytest.approx([0.1 * U_MAX, U_MAX, U_MAX])


def test_per_lane_value_tables():
    table = torch.tensor([[0.1, 1.0], [0.5, 1.0]], dtype=torch.float64) * U_MAX
    env = constrained(2, DiscreteParameter(table))
    out = env.step(env.reset().set("action", torch.tensor([0, 0])))["next"]
    assert out["applied_param"].squeeze(-1).tolist() == pytest.approx([0.1 * U_MAX, 0.5 * U_MAX])
    with pytest.raises(ValueError, match="lanes"):
        constrained(3, DiscreteParameter(table)).action_spec


def test_specs_come_through_transform_action_spec_and_leave_the_base_env_alone():
    env = constrained(3, DiscreteParameter([0.1 * U_MAX, U_MAX]))
    base_spec = env.base_env.full_action_spec.clone()
    assert env.action_spec.space.n == 2  # the index the policy sends
    assert env.base_env.full_action_spec == base_spec  # the env's own range, unchanged
    bounded = constrained(3).action_spec
    assert bounded.space.low.unique().item() == LOW and bounded.space.high.unique().item() == HIGH
    for cls in (LyapunovConstraint, DiscreteParameter):  # TorchRL's hook for actions, not an edit of the input spec
        assert "transform_action_spec" in vars(cls) and "transform_input_spec" not in vars(cls)


def test_a_partial_reset_audits_the_lanes_it_restarts_and_the_next_step_every_lane():
    env = constrained(3)
    td = env.reset()
    td = env.step(td.set("action", torch.full((3, 1), U_MAX, dtype=torch.float64)))["next"]
    td = td.exclude("reward", "done", "terminated", "truncated")
    obs = td["observation"].clone()
    obs[0, 0] = math.nan  # a caller hands the stateless env a broken state for a lane it keeps
    td["observation"] = obs
    out = env.reset(td.set("_reset", torch.tensor([[False], [True], [False]])))
    for key, value in env.transform[0].reset_audit(P.start_state(1)).items():
        assert torch.equal(out[key][1:2], value), key
    nxt = env.step(out.set("action", torch.full((3, 1), U_MAX, dtype=torch.float64)))["next"]
    assert nxt["lyapunov_violation"].squeeze(-1).tolist() == [True, False, False]
    assert nxt["outside_certified_set"].squeeze(-1).tolist() == [True, False, False]


def test_bad_constructor_arguments():
    with pytest.raises(ValueError, match="tolerance"):
        LyapunovConstraint(P, tolerance=-1.0)
    with pytest.raises(ValueError, match="values"):
        DiscreteParameter([])
    with pytest.raises(ValueError, match="values"):
        DiscreteParameter([0.1, math.nan])


def test_sanitize_param_counts_exactly_the_bad_ones():
    a = torch.tensor([LOW, HIGH, 0.5 * (LOW + HIGH), LOW - 1e-9, HIGH + 1e-9, math.nan], dtype=torch.float64)
    _, corrected = sanitize_param(a, LOW, HIGH, U_MAX)
    assert corrected.tolist() == [False, False, False, True, True, True]


# ---- safety under any action, from any state ---------------------------------------------------
any_action = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([math.nan, math.inf, -math.inf, 0.0, -0.0, -1e-300, 1e300, 2 * U_MAX, 1e-12]),
    st.floats(0.0, 1.0),
)
states = st.tuples(st.floats(-math.pi, math.pi - 1e-9), st.floats(-2.5, 2.5))


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(states, any_action), min_size=4, max_size=4),
       st.sampled_from(["dopri5", "rk4"]))
def test_zero_violations_for_any_action_from_any_state(lanes, method):
    env = constrained(4, integrator=IntegratorConfig(method=method))
    td = env.reset()
    td["observation"] = torch.tensor([s for s, _ in lanes], dtype=torch.float64)
    td["action"] = torch.tensor([[a] for _, a in lanes], dtype=torch.float64)
    out = env.step(td)["next"]
    assert not out["lyapunov_violation"].any(), out["lyapunov_decrease"]
    applied = out["applied_param"]
    assert ((applied >= LOW) & (applied <= HIGH)).all()
    outside_goal = out["lyapunov_before"] > 0
    # outside G2 the energy pump can only lower L (up to integration error far below tolerance)
    assert (out["lyapunov_decrease"][outside_goal] > -1e-9).all()


@pytest.mark.long  # (whole trials: the long checks, which CI runs)
def test_adversarial_policy_over_whole_trials():
    """An agent that flips between garbage and extremes for 300 steps never breaks the constraint."""
    env = constrained(8, integrator=IntegratorConfig(method="rk4"))
    torch.manual_seed(0)
    menu = torch.tensor([math.nan, math.inf, -math.inf, -5.0, 0.0, 1e-6, 0.3, 50.0], dtype=torch.float64)
    td = env.reset()
    violations = corrections = 0
    worst_rise = -math.inf
    for _ in range(300):
        td["action"] = menu[torch.randint(0, 8, (8, 1))]
        td, nxt_root = env.step_and_maybe_reset(td)
        nxt = td["next"]
        violations += int(nxt["lyapunov_violation"].sum())
        corrections += int(nxt["action_corrected"].sum())
        rise = nxt["lyapunov"] - nxt["lyapunov_before"].clamp_min(0)
        worst_rise = max(worst_rise, float(rise.max()))
        td = nxt_root
    assert violations == 0
    assert corrections > 0
    assert worst_rise < 1e-5


def _separatrix_states(n=2000):
    """Physical states with M within ±0.005 of 2, where the dissipation law is stiff."""
    g = torch.Generator().manual_seed(0)
    th = torch.rand(n, generator=g, dtype=torch.float64) * 2 * math.pi - math.pi
    energy = 2 + (torch.rand(n, generator=g, dtype=torch.float64) - 0.5) * 0.01
    thd2 = 2 * (energy - 1 - torch.cos(th))
    keep = thd2 > 0
    sign = torch.where(torch.rand(n, generator=g) < 0.5, -1.0, 1.0).double()
    x = torch.stack([th[keep], (thd2[keep].sqrt() * sign[keep])], -1)
    w = (torch.rand(x.shape[0], 1, generator=g, dtype=torch.float64) * HIGH).clamp_min(LOW)
    return x, w


class UnguardedPendulum(Pendulum):
    """The pendulum with the integrators' CLF-aware acceptance off (as for a closed loop that may
    raise L): what the audit alone sees of integration error."""

    descends = False


@pytest.mark.parametrize("config, guarded, safe", [
    (IntegratorConfig(), True, True), (IntegratorConfig(method="rk4"), True, True),
    (IntegratorConfig(method="rk4", substeps=20), True, True),
    (IntegratorConfig(method="rk4", substeps=20), False, False)],
    ids=["dopri5", "rk4-40", "rk4-20-refined", "rk4-20-unstable-unguarded"])
def test_violation_check_near_the_separatrix(config, guarded, safe):
    """The audit passes stable integrators and catches an unstable one (it can fail); with the
    CLF-aware acceptance on, the unstable RK4 × 20 refines its lanes instead of rising."""
    x, w = _separatrix_states()
    system = P if guarded else UnguardedPendulum()
    env = TransformedEnv(CLFEnv(system, num_envs=x.shape[0], integrator=config), LyapunovConstraint(system))
    td = env.reset()
    out = env.step(td.set("observation", x).set("action", w))["next"]
    rise = out["lyapunov"] - out["lyapunov_before"].clamp_min(0)
    tol = env.transform.tolerance
    if safe:
        assert not out["lyapunov_violation"].any()
        assert float(rise.max()) < tol / 2 and bool(torch.isfinite(out["observation"]).all())
    else:
        assert out["lyapunov_violation"].any()


@pytest.mark.parametrize("system", ["pendulum", "double_integrator", "cart_pole"])
@pytest.mark.parametrize("method", ["rk4", "dopri5"])
@pytest.mark.parametrize("native", [False, True])
def test_audit_fails_closed_on_non_finite_states(system, method, native):
    """A NaN, infinite or overflowing state handed to the stateless env is flagged, never passed as
    safe, and outside the certified set; dopri5 ends such lanes NaN at once rather than spending
    its step attempts."""
    import safe_rl

    cfg = IntegratorConfig(method=method, substeps=40, chunk=40, native=native and system == "pendulum")
    env = safe_rl.make_env(system, num_envs=5, integrator=cfg)
    td = env.reset()
    obs = td["observation"].clone()
    obs[1, 0] = math.nan
    obs[2, -1] = math.inf
    obs[3, 0] = -math.inf
    obs[4, -1] = 1e300  # finite, but its derivative overflows
    td["observation"] = obs
    td["action"] = torch.full((5, 1), env.base_env.system.param_high, dtype=torch.float64)
    out = env.step(td)["next"]
    assert out["lyapunov_violation"].squeeze(-1).tolist() == [False, True, True, True, True]
    assert out["outside_certified_set"].squeeze(-1).tolist() == [False, True, True, True, True]


def test_a_training_step_from_outside_the_certified_set_counts_as_a_violation():
    from safe_rl.training import ExperimentConfig
    from safe_rl.training.loop import _Run

    cfg = ExperimentConfig(algorithm="cacla", system="double_integrator", runs=3, trials=2)
    cfg.integrator.compile = False
    run = _Run(cfg, "cpu")
    obs = run.lanes.x.clone()
    obs[1] = 3.0 * obs[1]  # L nine times L(start): finite, descending, but outside the start's level set
    _, out, (_, _, any_violation) = run.step_fn(run.lanes._replace(x=obs))
    assert any_violation and out.violation.tolist() == [False, True, False]
    assert not out.not_finite.any()  # counted, not a reason to stop


def test_training_stops_with_the_lane_of_a_non_finite_state():
    from safe_rl.training import ExperimentConfig, NonFiniteStateError
    from safe_rl.training.loop import _Run

    cfg = ExperimentConfig(algorithm="sarsa", runs=3, trials=2)
    cfg.integrator.compile = False
    run = _Run(cfg, "cpu")
    obs = run.lanes.x.clone()
    obs[2, 1] = math.nan
    run.lanes = run.lanes._replace(x=obs)
    with pytest.raises(NonFiniteStateError, match="lane 2 .*step 1 of trial 1"):
        run.step()


def test_a_system_with_the_abstract_start_state_signature_gets_its_certified_level():
    """``start_state(batch, *, dtype, device)`` without defaults, as the base class declares it."""
    import safe_rl
    from safe_rl.systems import Pendulum

    class StrictPendulum(Pendulum):
        def start_state(self, batch, *, dtype, device):
            return super().start_state(batch, dtype=dtype, device=device)

    system = StrictPendulum()
    assert system.certified_level == pytest.approx(2.0)
    env = safe_rl.make_env(system, num_envs=2)
    td = env.reset()
    td["action"] = torch.full((2, 1), 0.1, dtype=torch.float64)
    assert not env.step(td)["next", "outside_certified_set"].any()
