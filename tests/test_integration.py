"""The batched integrators against scipy's RK45, closed forms and themselves."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

import reference
from safe_rl.integration import Integrator, integrate_dopri5, integrate_rk4
from safe_rl.integration.integrator import IntegratorConfig
from safe_rl.systems import Pendulum

U_MAX = 0.225
FRACTIONS = (0.1, 0.5, 0.9, 1.0, 2.0)


@pytest.fixture(scope="module")
def scipy_end_times():
    """Tight scipy RK45 solves of the same closed loop, integrated in one go."""
    return [reference.constant_w_end_time(f * U_MAX, rtol=1e-9, atol=1e-11) for f in FRACTIONS]


def _batched_end_times(config: IntegratorConfig, fractions=FRACTIONS) -> list[float]:
    p = Pendulum()
    integ = Integrator(p.closed_loop, p.goal_event, 0.25, config)
    n = len(fractions)
    w = torch.tensor(fractions, dtype=torch.float64).unsqueeze(-1) * U_MAX
    x = p.start_state(n)
    end = torch.full((n,), math.nan, dtype=torch.float64)
    t = 0.0
    while torch.isnan(end).any():
        assert t < 400, "a lane did not reach the goal"
        r = integ(x, w)
        end = torch.where(torch.isnan(end) & r.hit, t + r.hit_time, end)
        x = torch.where(torch.isnan(end).unsqueeze(-1), p.wrap(r.x), p.start_state(n))  # park finished lanes
        t += 0.25
    return end.tolist()


@pytest.mark.parametrize("config", [pytest.param(IntegratorConfig(), marks=pytest.mark.slow),
                                    pytest.param(IntegratorConfig(method="rk4"), marks=pytest.mark.long)],
                         ids=["dopri5", "rk4"])
def test_end_times_agree_with_scipy(config, scipy_end_times):
    # (eager rk4 skips w = 0.1·u_max, the longest trajectory; the native rk4 is checked on it in
    # test_native.py, with the same arithmetic)
    first = 1 if config.method == "rk4" else 0
    ours = _batched_end_times(config, FRACTIONS[first:])
    for f, a, b in zip(FRACTIONS[first:], ours, scipy_end_times[first:]):
        assert abs(a - b) < 0.01, f"w = {f}·u_max: ours {a:.5f} s, scipy {b:.5f} s"


def test_one_interval_matches_scipy_states():
    """Every lane's state after one held-w interval equals a tight scipy solve."""
    p = Pendulum()
    rng = np.random.default_rng(1)
    x0 = np.column_stack([rng.uniform(-math.pi, math.pi, 16), rng.uniform(-1.5, 1.5, 16)])
    ws = rng.uniform(0.05 * U_MAX, 2 * U_MAX, 16)
    r = Integrator(p.closed_loop, None, 0.25)(torch.tensor(x0), torch.tensor(ws).unsqueeze(-1))
    for i in range(16):
        sol = solve_ivp(reference.closed_loop, (0, 0.25), x0[i], args=(ws[i],), rtol=1e-11, atol=1e-12)
        assert np.allclose(r.x[i].numpy(), sol.y[:, -1], atol=1e-5)


def test_dopri5_on_a_closed_form():
    """Harmonic oscillator: x(t) = cos t, to the tolerance asked for."""
    rhs = lambda x, w: torch.stack((x[:, 1], -w[:, 0] * x[:, 0]), -1)  # noqa: E731
    x0 = torch.tensor([[1.0, 0.0], [1.0, 0.0]], dtype=torch.float64)
    w = torch.tensor([[1.0], [4.0]], dtype=torch.float64)
    r = integrate_dopri5(rhs, x0, w, 2.0, rtol=1e-9, atol=1e-12)
    assert r.x[0, 0].item() == pytest.approx(math.cos(2.0), abs=1e-8)
    assert r.x[1, 0].item() == pytest.approx(math.cos(4.0), abs=1e-8)
    r4 = integrate_rk4(rhs, x0, w, 2.0, substeps=200, chunk=5)
    assert r4.x[0, 0].item() == pytest.approx(math.cos(2.0), abs=1e-9)


def test_event_located_inside_a_step():
    """Constant velocity toward the origin: the entry time is known exactly."""
    rhs = lambda x, w: w.expand_as(x)  # noqa: E731
    event = lambda x: x[:, 0] ** 2 - 0.25  # inside |x| ≤ 0.5  # noqa: E731
    x0 = torch.tensor([[1.0], [3.0], [-0.2]], dtype=torch.float64)
    w = torch.tensor([[-1.0], [-1.0], [0.0]], dtype=torch.float64)
    for r in (integrate_dopri5(rhs, x0, w, 1.0, event=event),
              integrate_rk4(rhs, x0, w, 1.0, event=event, substeps=5, chunk=5)):
        assert r.hit.tolist() == [True, False, True]
        assert r.hit_time[0].item() == pytest.approx(0.5, abs=1e-10)
        assert r.hit_time[2].item() == 0.0  # already inside at the start
        assert r.x[0, 0].item() == pytest.approx(0.5, abs=1e-10)


def test_batched_equals_one_lane_at_a_time():
    p = Pendulum()
    torch.manual_seed(3)
    x = torch.stack([torch.rand(6) * 2 * math.pi - math.pi, torch.rand(6) * 2 - 1], -1).double()
    w = (torch.rand(6, 1) * 0.4 + 0.02).double()
    for config in (IntegratorConfig(method="rk4"), IntegratorConfig()):
        integ = Integrator(p.closed_loop, p.goal_event, 0.25, config)
        batched = integ(x, w)
        for i in range(6):
            single = integ(x[i:i + 1], w[i:i + 1])
            # rk4 is lane-wise identical; dopri5's lanes choose their own steps and agree to tolerance
            tol = 0.0 if config.method == "rk4" else 1e-12
            assert torch.allclose(batched.x[i], single.x[0], atol=tol, rtol=0)


@pytest.mark.parametrize("kwargs, name", [({"method": "euler"}, "method"), ({"rtol": 0.0}, "rtol"),
                                          ({"substeps": 7, "chunk": 5}, "substeps")])
def test_bad_integrator_config(kwargs, name):
    with pytest.raises(ValueError, match=name):
        IntegratorConfig(**kwargs).validate()


def test_bad_duration():
    p = Pendulum()
    with pytest.raises(ValueError, match="duration"):
        Integrator(p.closed_loop, None, 0.0)


@pytest.mark.long  # (tens of seconds: the long checks, which CI runs too)
def test_taper_changes_end_times_by_milliseconds_only():
    """The tapered law (default) against the paper's hard switch at M = 2, tight scipy solves."""
    for f in (0.5, 1.0):
        hard = reference.constant_w_end_time(f * U_MAX, rtol=1e-9, atol=1e-11, taper=False)
        soft = reference.constant_w_end_time(f * U_MAX, rtol=1e-9, atol=1e-11, taper=True)
        assert abs(hard - soft) < 0.005


def _pendulum_lanes(n: int = 8, seed: int = 5):
    """Random states and parameters; lane 0 enters the goal inside the interval, lane 1 starts in it."""
    gen = torch.Generator().manual_seed(seed)
    x = torch.stack([torch.rand(n, generator=gen) * 2 * math.pi - math.pi,
                     torch.rand(n, generator=gen) * 4 - 2], -1).double()
    x[:2] = torch.tensor([[0.0035, -0.011], [0.004, 0.0]], dtype=torch.float64)
    w = (torch.rand(n, 1, generator=gen) * 0.4 + 0.02).double()
    return x, w


def test_pendulum_column_form_equals_tensor_form():
    """The fused column path computes exactly what the (N, 2) path computes."""
    p = Pendulum()
    x, w = _pendulum_lanes()
    prepared = p.prepare_param(w)
    cols = tuple(x.split(1, -1))
    assert torch.equal(torch.cat(p.closed_loop_columns(cols, prepared), -1), p.closed_loop_prepared(x, prepared))
    assert torch.equal(p.goal_event_columns(cols), p.goal_event(x))
    # the base class's adapters (what a user system without column overrides gets)
    from safe_rl.systems.base import ControlAffineSystem
    generic = ControlAffineSystem.closed_loop_columns(p, cols, prepared)
    assert torch.equal(torch.cat(generic, -1), p.closed_loop_prepared(x, prepared))
    assert torch.equal(ControlAffineSystem.goal_event_columns(p, cols), p.goal_event(x))


def test_rk4_columns_and_branch_free_refinement_equal_the_plain_path():
    """Column rhs vs adapted tensor rhs, and refinement run every interval vs only on a hit."""
    import functools

    from safe_rl.integration.rk4 import rk4_refine

    p = Pendulum()
    x, w = _pendulum_lanes()
    prepared = p.prepare_param(w)
    plain = integrate_rk4(p.closed_loop_prepared, x, prepared, 0.25, event=p.goal_event, substeps=40, chunk=10)
    assert plain.hit[:2].all() and not plain.hit[2:].any()
    assert 0 < plain.hit_time[0] < 0.25 and plain.hit_time[1] == 0
    h = 0.25 / 40
    refine = functools.partial(rk4_refine, p.goal_event_columns, h, 0.25)
    cols = integrate_rk4(p.closed_loop_columns, x, prepared, 0.25, event=p.goal_event_columns, substeps=40,
                         chunk=10, refine_fn=refine, columns=True)
    assert torch.equal(cols.hit, plain.hit)
    assert torch.allclose(cols.x, plain.x, atol=1e-14, rtol=0)
    assert torch.allclose(cols.hit_time, plain.hit_time, atol=1e-14, rtol=0)
    # the env's integrator (columns from the system) agrees with the same reference
    integ = Integrator(p.closed_loop_prepared, p.goal_event, 0.25, IntegratorConfig(method="rk4", chunk=10),
                       prepare=p.prepare_param, rhs_columns=p.closed_loop_columns,
                       event_columns=p.goal_event_columns)
    r = integ(x, w)
    assert torch.allclose(r.x, plain.x, atol=1e-14, rtol=0) and torch.equal(r.hit, plain.hit)


@pytest.mark.long
def test_the_compiled_torch_dopri5_interval_is_the_eager_one(caplog):
    """A system without a C closed loop runs the torch Dormand–Prince compiled (the interval one
    graph, its step attempts a while-loop in it, the goal entry a branch of an attempt): the same
    intervals as the eager definition, to rounding, with lanes that enter the goal, lanes that do
    not and a lane that cannot start, and the same attempts."""
    from safe_rl.integration.integrator import IntegratorConfig
    from safe_rl.systems import Pendulum

    p = Pendulum()
    gen = torch.Generator().manual_seed(3)
    n = 48
    theta = (torch.rand(n, generator=gen, dtype=torch.float64) * 2 - 1) * math.pi
    theta_dot = (torch.rand(n, generator=gen, dtype=torch.float64) * 2 - 1) * 3.0
    x = torch.stack((theta, theta_dot), -1)
    x[: n // 3, 0] = 0.05 * (torch.rand(n // 3, generator=gen, dtype=torch.float64) - 0.5)  # near the top
    x[: n // 3, 1] = 0.0
    x[-1] = float("nan")
    w = p.param_low + (p.param_high - p.param_low) * torch.rand(n, 1, generator=gen, dtype=torch.float64)

    def integrator(compile: bool, event=p.goal_event) -> Integrator:
        return Integrator(p.closed_loop_prepared, event, 0.25, IntegratorConfig(method="dopri5", compile=compile),
                          prepare=p.prepare_param, lyapunov=p.lyapunov)

    eager, compiled = integrator(False), integrator(True)
    for _ in range(2):  # the second call runs the graph compiled by the first
        with caplog.at_level(logging.WARNING, logger="safe_rl.integration.integrator"):
            a, b = eager(x, w), compiled(x, w)
        assert compiled.backend == "compiled-dopri5" and not caplog.records  # compiled, no fallback
        assert torch.equal(a.hit, b.hit) and bool(a.hit.any()) and not bool(a.hit[:-1].all())
        torch.testing.assert_close(b.x, a.x, rtol=1e-10, atol=1e-12, equal_nan=True)
        torch.testing.assert_close(b.hit_time, a.hit_time, rtol=0, atol=1e-10)
        assert bool(torch.isnan(b.x[-1]).all()) and a.attempts == b.attempts
    # without a goal event (no attempt enters one): the same, and no lane is hit
    a, b = integrator(False, event=None)(x, w), integrator(True, event=None)(x, w)
    assert not bool(a.hit.any()) and not bool(b.hit.any())
    torch.testing.assert_close(b.x, a.x, rtol=1e-10, atol=1e-12, equal_nan=True)


@pytest.mark.slow
@pytest.mark.parametrize("system", ["double_integrator", "cart_pole"])
def test_every_systems_compiled_torch_dopri5_interval_runs_and_is_the_eager_one(system):
    """The other systems' closed loops and ``L`` inside the compiled interval's while-loop (the
    pendulum's: above). The double integrator's ``L`` (an ``einsum``) there crashed the process
    under inductor's C++ wrapper, which is why a graph with a loop runs the Python one
    (:func:`safe_rl.compile_options.host_wrapper_options`)."""
    from safe_rl.integration.integrator import IntegratorConfig
    from safe_rl.systems.registry import make_system

    s = make_system(system)
    gen = torch.Generator().manual_seed(5)
    x = s.start_state(6) + 0.05 * torch.randn(6, s.state_dim, generator=gen, dtype=torch.float64)
    w = s.param_low + (s.param_high - s.param_low) * torch.rand(6, 1, generator=gen, dtype=torch.float64)

    def integrator(compile: bool) -> Integrator:
        return Integrator(s.closed_loop_prepared, s.goal_event, s.decision_interval,
                          IntegratorConfig(method="dopri5", compile=compile), prepare=s.prepare_param,
                          lyapunov=s.lyapunov if s.descends else None)

    eager, compiled = integrator(False), integrator(True)
    for _ in range(3):
        a, b = eager(x, w), compiled(x, w)
        assert compiled.backend == "compiled-dopri5"
        torch.testing.assert_close(b.x, a.x, rtol=1e-10, atol=1e-12, equal_nan=True)
        assert torch.equal(a.hit, b.hit) and a.attempts == b.attempts > 0
        x = a.x


def test_a_vector_field_that_cannot_be_compiled_whole_runs_eagerly_with_a_warning(caplog):
    """The compiled Dormand–Prince interval is one graph (its attempts a loop in it), which a graph
    break in the system's code cannot sit inside: the integrator then says so and runs the same
    definition eagerly, with the eager numbers, instead of failing the run (as past the limit of
    compiles one function may keep: below)."""
    from safe_rl.integration.integrator import IntegratorConfig
    from safe_rl.systems import Pendulum

    p = Pendulum()

    def untraceable(x, w):  # e.g. a call torch.compile cannot trace: a graph break
        torch._dynamo.graph_break()
        return p.closed_loop_prepared(x, w)

    x = p.start_state(4)
    x[:, 1] = torch.linspace(0.1, 1.0, 4, dtype=torch.float64)
    w = torch.full((4, 1), 0.3, dtype=torch.float64)
    compiled = Integrator(untraceable, p.goal_event, 0.25, IntegratorConfig(method="dopri5", compile=True),
                          prepare=p.prepare_param, lyapunov=p.lyapunov)
    eager = Integrator(untraceable, p.goal_event, 0.25, IntegratorConfig(method="dopri5"),
                       prepare=p.prepare_param, lyapunov=p.lyapunov)
    assert compiled.backend == "compiled-dopri5"
    with caplog.at_level(logging.WARNING, logger="safe_rl.integration.integrator"):
        a, b = compiled(x, w), eager(x, w)
    assert compiled.backend == "eager-dopri5"
    assert any("could not be compiled" in r.getMessage() for r in caplog.records)
    assert torch.equal(a.x, b.x) and torch.equal(a.hit, b.hit) and a.attempts == b.attempts > 0
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="safe_rl.integration.integrator"):
        assert torch.equal(compiled(x, w).x, b.x)  # and stays eager, without another warning
    assert not caplog.records



def test_a_compile_past_its_recompile_limit_runs_eagerly_with_a_warning(caplog):
    """A whole-graph compile fails, rather than falling back, once its function has reached its
    recompile limit: the interval then runs eagerly too, with the eager numbers."""
    from safe_rl.integration.integrator import IntegratorConfig
    from safe_rl.systems import Pendulum

    p = Pendulum()
    compiled = Integrator(p.closed_loop_prepared, p.goal_event, 0.25, IntegratorConfig(method="dopri5", compile=True),
                          prepare=p.prepare_param, lyapunov=p.lyapunov)
    eager = Integrator(p.closed_loop_prepared, p.goal_event, 0.25, IntegratorConfig(method="dopri5"),
                       prepare=p.prepare_param, lyapunov=p.lyapunov)

    def at_the_limit(x, w):  # what the compiled interval raises there (with fullgraph=True)
        raise torch._dynamo.exc.FailOnRecompileLimitHit("Hard failure due to fullgraph=True")

    compiled._step = at_the_limit
    x = p.start_state(3)
    w = torch.full((3, 1), 0.3, dtype=torch.float64)
    with caplog.at_level(logging.WARNING, logger="safe_rl.integration.integrator"):
        a = compiled(x, w)
    assert compiled.backend == "eager-dopri5" and "FailOnRecompileLimitHit" in caplog.text
    b = eager(x, w)
    assert torch.equal(a.x, b.x) and a.attempts == b.attempts
