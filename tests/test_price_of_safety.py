"""The price of safety to the global optimum: extremal scan, its cross-checks, the safe family."""

from __future__ import annotations

import json
import math
import os
import stat
import time

import numpy as np
import pytest
import torch

from safe_rl.price_of_safety.bounds import double_integrator_time_optimal
from safe_rl.cli import main
from safe_rl.price_of_safety.extremals import bang_bang_replay, costate_directions, hamiltonian_field, time_optimal_by_extremals
from safe_rl.price_of_safety import price_of_safety
from safe_rl.price_of_safety.result_cache import ResultCache
from safe_rl.price_of_safety.safe_family import best_family_policy
from safe_rl.systems import DoubleIntegrator, Pendulum
from safe_rl.price_of_safety.time_optimal import zero_order_hold_solve


def test_costate_equation_is_minus_the_hamiltonian_gradient():
    """ṗ = −∂H/∂x by autograd equals the pendulum's by hand: ṗ₁ = −p₂·cos θ, ṗ₂ = −p₁."""
    p_sys = Pendulum()
    x = torch.tensor([[0.3, -1.2], [2.5, 0.4]], dtype=torch.float64)
    p = torch.tensor([[0.6, 0.8], [-0.3, 0.2]], dtype=torch.float64)
    xdot, pdot, s = hamiltonian_field(p_sys, x, p)
    u = torch.where(s > 0, -0.225, 0.225)  # minimises pᵀg·u
    assert torch.allclose(xdot, torch.stack((x[:, 1], torch.sin(x[:, 0]) + u[:, 0]), -1))
    assert torch.allclose(pdot, torch.stack((-p[:, 1] * torch.cos(x[:, 0]), -p[:, 0]), -1))
    dirs, exhaustive = costate_directions(2, 8)
    assert exhaustive and torch.allclose(dirs.norm(dim=-1), torch.ones(8, dtype=torch.float64))
    dirs4, exhaustive4 = costate_directions(4, 64)
    assert not exhaustive4 and dirs4.shape == (64, 4)


@pytest.fixture(scope="module")
def di_extremal():
    """The double integrator's extremal scan (720 directions, eager), shared by the tests that read it."""
    return time_optimal_by_extremals(DoubleIntegrator(), directions=720, horizon=3.0)


def test_extremal_scan_hits_the_double_integrator_closed_form(di_extremal):
    di = DoubleIntegrator()
    exact = double_integrator_time_optimal(di)["to_goal"]
    r = di_extremal
    assert r.exhaustive and len(r.switch_times) == 1  # bang-bang with one switch, as the closed form
    assert abs(r.end_time - exact) < 5e-3
    assert abs(r.replayed_time - exact) < 5e-3  # solve_ivp under the same arcs
    # no extremal is faster than the exact optimum (a feasible control cannot beat it)
    assert r.end_time >= exact - 1e-3


def test_bang_bang_replay_misses_when_the_switch_is_wrong(di_extremal):
    di = DoubleIntegrator()
    r = di_extremal
    assert math.isinf(bang_bang_replay(di, [r.switch_times[0] + 0.3], r.torques, 3.0))


@pytest.mark.slow
def test_hold_optimum_is_never_below_the_continuous_one(di_extremal):
    di = DoubleIntegrator()
    r = di_extremal
    hold = zero_order_hold_solve(di, r.switch_times, r.torques, r.end_time)
    assert hold.converged
    assert r.end_time - 1e-6 <= hold.end_time < r.end_time + 0.05  # 10 Hz decisions cost a few ms here
    assert max(abs(u) for u in hold.torques) <= di.params.u_max


@pytest.mark.slow
def test_safe_family_rollout_is_never_slower_than_its_bases_and_is_achieved():
    di = DoubleIntegrator()
    r = best_family_policy("double_integrator", values=5, bases=[0.0, 0.31, 1.0])
    exact = double_integrator_time_optimal(di)["to_goal"]
    assert exact <= r.end_time <= r.base_time
    assert r.end_time < r.base_time - 0.1  # a state-dependent w beats every constant one here
    # achieved: the same parameters, replayed through the constrained env, end at the same time
    import safe_rl

    env = safe_rl.make_env("double_integrator")
    td = env.reset()
    for k, w in enumerate(r.params):
        nxt = env.step(td.set("action", torch.tensor([[w]], dtype=torch.float64)))["next"]
        assert not bool(nxt["lyapunov_violation"].any())
        if bool(nxt["terminated"].any()):
            break
        td = nxt
    assert k == len(r.params) - 1
    assert float(nxt["time"]) == pytest.approx(r.end_time, abs=2e-3)  # the env's default dopri5 vs RK4


def test_result_cache_is_private_atomic_and_ignores_bad_entries(tmp_path):
    cache = ResultCache("t", root=tmp_path)
    calls = []
    value = cache.get_or_compute({"a": 1}, lambda: calls.append(1) or {"v": 2.5})
    assert value == {"v": 2.5} and cache.get_or_compute({"a": 1}, lambda: calls.append(1)) == {"v": 2.5}
    assert len(calls) == 1
    assert stat.S_IMODE(os.stat(cache.folder).st_mode) == 0o700
    path = cache.path({"a": 1})
    path.write_text("{not json")  # corrupt: ignored and recomputed, then overwritten with a good entry
    assert cache.get({"a": 1}) is None
    assert cache.get_or_compute({"a": 1}, lambda: {"v": 3.0}) == {"v": 3.0}
    other = json.loads(path.read_text())
    other["key"] = "something else"  # an entry that claims another key is not used
    path.write_text(json.dumps(other))
    assert cache.get({"a": 1}) is None
    assert not list(cache.folder.glob(".tmp-*"))


@pytest.mark.long  # (tens of seconds: the long checks, which CI runs too)
def test_bound_cli_json_is_one_standard_object(capsys, tmp_path):
    np.savez(tmp_path / "records.npz", end_time=np.array([[5.0, 3.0], [5.0, 2.5]]))
    args = ["bound", "--system", "double_integrator", "--grid", "6", "--directions", "720", "--family-values", "3",
            "--no-shooting", "--records", str(tmp_path / "records.npz"), "--json"]
    assert main(args) == 0
    captured = capsys.readouterr()
    out = json.loads(captured.out, parse_constant=lambda c: pytest.fail(f"non-standard JSON {c}"))
    assert out["system"] == "double_integrator" and out["cache"].endswith("bounds")
    rows = {r["key"]: r for r in out["rows"]}
    assert set(rows) == {"time_optimal_closed_form", "time_optimal_to_origin", "best_constant", "time_optimal",
                         "safe_family", "learner"}
    assert "trial 2 (mean of 2 runs)" in rows["learner"]["label"] and rows["learner"]["end_time"] == 2.75
    assert rows["time_optimal"]["kind"] == "global optimum"
    assert abs(rows["time_optimal"]["end_time"] - rows["time_optimal_closed_form"]["end_time"]) < 5e-3
    assert rows["time_optimal"]["end_time"] <= rows["safe_family"]["end_time"] <= rows["best_constant"]["end_time"]
    assert "extremal scan" in captured.err  # progress on stderr
    assert main(["bound", "--system", "double_integrator", "--directions", "0"]) == 2
    assert "--directions must lie in [1, " in capsys.readouterr().err


@pytest.mark.long  # two minutes of one core, cold: bash scripts/test.sh --long
def test_pendulum_price_of_safety_to_the_global_optimum():
    """The issue's figures: the scan's minimum, cross-checked within 1 %, and the safe ceiling."""
    start = time.perf_counter()
    rows = {r.key: r for r in price_of_safety("pendulum")}
    cold = time.perf_counter() - start
    t_opt = rows["time_optimal"]
    assert t_opt.kind == "global optimum"
    assert abs(rows["time_optimal_cross_check"].end_time - t_opt.end_time) <= 0.01 * t_opt.end_time
    assert rows["energy_lower_bound"].end_time < t_opt.end_time <= rows["zero_order_hold"].end_time + 1e-6
    assert t_opt.end_time <= rows["safe_family"].end_time <= rows["best_constant"].end_time + 1e-12
    # the second call reads every expensive row from the cache
    start = time.perf_counter()
    again = {r.key: r for r in price_of_safety("pendulum")}
    assert time.perf_counter() - start < min(10.0, cold / 3)
    assert {k: r.end_time for k, r in again.items()} == {k: r.end_time for k, r in rows.items()}


def test_extremal_rk4_step_is_the_integrators_rk4():
    """The scan's own RK4 step of the state–costate field equals integrate_rk4's on that field."""
    from safe_rl.price_of_safety.extremals import extremal_rk4_step
    from safe_rl.integration.rk4 import integrate_rk4

    p_sys = Pendulum()
    gen = torch.Generator().manual_seed(1)
    x = torch.randn(64, 2, generator=gen, dtype=torch.float64) * 2
    p = torch.randn(64, 2, generator=gen, dtype=torch.float64)

    def field(xp: torch.Tensor, _w) -> torch.Tensor:
        xdot, pdot, _ = hamiltonian_field(p_sys, xp[:, :2], xp[:, 2:])
        return torch.cat((xdot, pdot), -1)

    with torch.no_grad():
        ours = torch.cat(extremal_rk4_step(p_sys, x, p, 0.01), -1)
        theirs = integrate_rk4(field, torch.cat((x, p), -1), None, 0.01, substeps=1, chunk=1).x
    assert torch.equal(ours, theirs)


def test_transcription_flow_is_the_env_rk4_on_each_interval():
    """Intervals of different lengths in one call: each as integrate_rk4 over its own length."""
    from safe_rl.integration.rk4 import integrate_rk4
    from safe_rl.price_of_safety.time_optimal import _Transcription

    p_sys = Pendulum()
    tr = _Transcription(p_sys, np.zeros(2), intervals=3, substeps=4)
    x = np.array([[np.pi, 0.0], [1.0, -0.5], [-2.0, 1.5]])
    u, h = np.array([0.225, -0.1, 0.0]), np.array([0.25, 0.1, 0.4])
    flowed = tr.flow(x, u, h)
    for k in range(3):
        alone = integrate_rk4(p_sys.dynamics, torch.from_numpy(x[k:k + 1]), torch.tensor([[u[k]]]), float(h[k]),
                              substeps=4, chunk=4).x.numpy()
        np.testing.assert_allclose(flowed[k:k + 1], alone, rtol=0, atol=1e-14)


@pytest.mark.parametrize("system", [Pendulum(), DoubleIntegrator()], ids=["pendulum", "double_integrator"])
@pytest.mark.parametrize("hold", [None, 0.25], ids=["free", "hold"])
def test_grouped_continuity_jacobian_is_slsqps_one_at_a_time_jacobian_bit_for_bit(system, hold):
    """The grouped forward differences give exactly the quotients SLSQP's own differencing of
    every variable alone gives, at the seed, at a perturbed point and with torques at their bounds."""
    from scipy.optimize._numdiff import approx_derivative

    from safe_rl.price_of_safety.time_optimal import SLSQP_STEP, _Transcription

    n, d = 12, system.state_dim
    low, high = float(system.control_low.reshape(-1)[0]), float(system.control_high.reshape(-1)[0])
    tr = _Transcription(system, system.start_state(1, dtype=torch.float64)[0].numpy(), n, 4, hold)
    box = (np.array([1e-3] + [low] * n + [-np.inf] * (n * d)), np.array([5.0] + [high] * n + [np.inf] * (n * d)))
    rng = np.random.default_rng(0)
    for trial in range(3):
        u = rng.uniform(low, high, n)
        if trial == 2:
            u[::2] = high  # at a bound: the step turns back there
            u[1::4] = low
        z = np.concatenate(([0.2 + rng.uniform()], u, rng.normal(0, 1, n * d)))
        dense = approx_derivative(tr.continuity, z, method="2-point", abs_step=SLSQP_STEP, bounds=box)
        grouped = tr.continuity_jacobian(box)(z)
        assert np.array_equal(dense, grouped), np.abs(dense - grouped).max()


@pytest.mark.slow
def test_a_lanes_recorded_arcs_in_a_fan_are_those_of_its_direction_scanned_alone():
    """The arcs the finest fan records for a lane (where the fastest extremal's come from) are
    the switch times and torques of that direction scanned by itself, to rounding."""
    from safe_rl.price_of_safety.extremals import scan_extremals

    di = DoubleIntegrator()
    dirs, _ = costate_directions(2, 360)
    entry, switching = scan_extremals(di, dirs, 3.0, 0.01, record=True)
    lanes = [i for i in range(0, 360, 7) if switching.arcs(i)[0]][:3] + [int(np.argmin(entry.numpy()))]
    assert len(lanes) == 4
    for lane in lanes:
        alone_entry, alone = scan_extremals(di, dirs[lane:lane + 1], 3.0, 0.01, record=True)
        switches, torques = switching.arcs(lane)
        alone_switches, alone_torques = alone.arcs(0)
        assert torques == alone_torques and len(torques) == len(switches) + 1
        np.testing.assert_allclose(switches, alone_switches, rtol=0, atol=1e-12)
        assert float(alone_entry[0]) == pytest.approx(float(entry[lane]), abs=1e-12, nan_ok=True) or (
            math.isinf(float(alone_entry[0])) and math.isinf(float(entry[lane])))
    # a lane that entered the goal has no switch after its entry
    first = int(np.argmin(entry.numpy()))
    assert math.isfinite(float(entry[first])) and all(t < float(entry[first]) for t in switching.arcs(first)[0])


@pytest.mark.long
def test_the_compiled_scan_is_the_eager_scan():
    """The scan's node under torch.compile (what a large fan runs) finds what the eager node finds:
    the same entries to rounding, the same basins and the same arcs."""
    from safe_rl.price_of_safety.extremals import _basins, scan_extremals

    p_sys = Pendulum()
    dirs, _ = costate_directions(2, 600)
    eager, eager_sw = scan_extremals(p_sys, dirs, 17.5, 0.01, record=True, compile=False)
    compiled, compiled_sw = scan_extremals(p_sys, dirs, 17.5, 0.01, record=True, compile=True)
    both = torch.isfinite(eager)
    assert bool(both.any()) and torch.equal(both, torch.isfinite(compiled))
    torch.testing.assert_close(compiled[both], eager[both], rtol=0, atol=1e-9)
    assert _basins(compiled.numpy(), 4) == _basins(eager.numpy(), 4)
    for lane in _basins(eager.numpy(), 4):
        assert compiled_sw.arcs(lane)[1] == eager_sw.arcs(lane)[1]
        np.testing.assert_allclose(compiled_sw.arcs(lane)[0], eager_sw.arcs(lane)[0], rtol=0, atol=1e-9)


def test_a_scan_that_stops_once_the_fastest_basins_are_known_finds_what_the_whole_scan_finds():
    from safe_rl.price_of_safety.extremals import _basins, scan_extremals

    di = DoubleIntegrator()
    dirs, _ = costate_directions(2, 360)
    whole = scan_extremals(di, dirs, 3.0, 0.01).numpy()  # two neighbouring directions enter: one basin
    early = scan_extremals(di, dirs, 3.0, 0.01, enough=lambda e: len(_basins(e.numpy(), 1)) >= 1).numpy()
    assert np.isfinite(whole).sum() == 2 and np.isfinite(early).sum() == 1  # it did stop early ...
    assert _basins(early, 1) == _basins(whole, 1)  # ... with the same fastest basin, to the bit
    assert np.array_equal(early[_basins(early, 1)], whole[_basins(whole, 1)])
