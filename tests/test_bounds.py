"""The price-of-safety bounds: exact for the double integrator, rigorous for the pendulum."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from safe_rl.price_of_safety.bounds import (best_constant_parameter, constant_parameter_end_times, double_integrator_time_optimal,
                            pendulum_energy_lower_bound)
from safe_rl.cli import main
from safe_rl.evaluation import rollout_constant
from safe_rl.systems import DoubleIntegrator, Pendulum, minimum_time_to_origin


@pytest.mark.parametrize("radius", [1e-4, 1e-7])
def test_double_integrator_bound_tends_to_the_closed_form(radius):
    b = double_integrator_time_optimal(DoubleIntegrator(goal_radius=radius))
    assert b["to_origin"] == minimum_time_to_origin(1.0, 0.0) == 2.0
    assert b["to_goal"] <= b["to_origin"]
    assert b["to_origin"] - b["to_goal"] < 10 * math.sqrt(radius)  # entry near the origin costs O(√r)


def test_double_integrator_bound_beats_every_bang_bang_on_a_dense_grid():
    """Brute force: simulate every switch time and sample the second arc densely (analytic arcs)."""
    di = DoubleIntegrator()
    best = double_integrator_time_optimal(di)["to_goal"]
    r2 = di.params.goal_radius**2
    t1 = np.linspace(0, 2.0, 801)[:, None]
    tau = np.linspace(0, 3.0, 6001)[None, :]
    p1, v1 = 1.0 - 0.5 * t1**2, -t1  # u = −1 from (1, 0)
    p, v = p1 + v1 * tau + 0.5 * tau**2, v1 + tau  # then u = +1
    inside = p**2 + v**2 <= r2
    times = np.where(inside, t1 + tau, np.inf).min(1)
    assert times.min() >= best - 1e-9  # nothing on the grid is faster than the solver's optimum
    assert times.min() - best < 5e-3  # and the grid comes close to it


def test_pendulum_lower_bound_is_below_everything_achieved():
    p = Pendulum()
    lb = pendulum_energy_lower_bound(p)
    assert lb == pytest.approx(2.0 / 0.225, rel=1e-4)  # √(2·M_top)/u_max with M_top = 2
    assert lb < rollout_constant("pendulum", 0.225).end_time


@pytest.mark.slow
def test_constant_parameters_as_lanes_match_single_rollouts():
    values = [0.0, 0.31, 0.5]
    batched = constant_parameter_end_times("double_integrator", values)
    for w, t in zip(values, batched):
        assert t == pytest.approx(rollout_constant("double_integrator", w).end_time, abs=1e-9)
    w, t = best_constant_parameter("double_integrator", grid=8)
    assert 0.25 < w < 0.4 and t < min(batched) + 0.01  # an 8-point scan lands within 10 ms of w = 0.31


def test_parameter_steps_go_through_the_constraint_and_stop_stepping_finished_lanes():
    """The one rollout maps every action (adversarial leading values too) into the safe range,
    audits each step, agrees with env.step, and steps a lane no more once its trial has ended."""
    import safe_rl
    from safe_rl.evaluation import parameter_steps, trial_end_times

    env = safe_rl.make_env("double_integrator", num_envs=3)
    action = torch.tensor([[0.31], [0.31], [1.0]], dtype=torch.float64)
    leading = torch.tensor([[math.nan], [math.inf], [-1e300]], dtype=torch.float64)
    steps = list(parameter_steps(env, action, leading=leading))
    first = steps[0]
    assert first["action_corrected"].squeeze(-1).tolist() == [True, True, True]
    sys_ = env.base_env.system
    assert first["applied_param"].squeeze(-1).tolist() == [sys_.param_fallback, sys_.param_high, sys_.param_low]
    assert not any(bool(s["lyapunov_violation"].any()) for s in steps)
    # the same trial through TorchRL's env.step, lane by lane
    td = env.reset()
    for k, entries in enumerate(steps):
        td.set("action", leading if k == 0 else action)
        nxt = env.step(td)["next"]
        running = ~torch.stack([s["done"] for s in steps[:k]]).any(0) if k else torch.ones_like(nxt["done"])
        for key in ("observation", "time", "lyapunov", "applied_param"):
            assert torch.equal(entries[key][running.squeeze(-1)], nxt[key][running.squeeze(-1)]), (k, key)
        td = nxt.exclude("reward", "done", "terminated", "truncated")
    # a finished lane keeps its last entries (not stepped again), and is counted once per decision it ran
    end, spent = trial_end_times(iter(steps))
    ran = [int(sum(not bool(s["done"][i]) for s in steps[:-1])) + 1 for i in range(3)]
    assert spent == sum(ran)
    for i, n in enumerate(ran):
        assert all(torch.equal(s["observation"][i], steps[n - 1]["observation"][i]) for s in steps[n - 1:])
        assert end[i].item() == pytest.approx(float(steps[n - 1]["time"][i]))


def test_parameter_steps_refuse_mismatched_shapes():
    import safe_rl
    from safe_rl.evaluation import parameter_steps

    env = safe_rl.make_env("double_integrator", num_envs=2)
    with pytest.raises(ValueError, match=r"action must have shape \(2, 1\)"):
        next(parameter_steps(env, torch.zeros(3, 1, dtype=torch.float64)))
    with pytest.raises(ValueError, match="leading must have shape"):
        next(parameter_steps(env, torch.zeros(2, 1, dtype=torch.float64), leading=torch.zeros(2)))


def test_bound_cli_refuses_bad_records_before_computing(capsys, tmp_path):
    cheap = ["bound", "--system", "double_integrator", "--quiet"]
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    np.savez(tmp_path / "flat.npz", end_time=np.array([5.0, 3.0]))
    for name, needle in (("junk.npz", "not a records file"), ("flat.npz", "expected (runs, trials)"),
                         ("missing.npz", "no such file")):
        assert main(cheap + ["--records", str(tmp_path / name)]) == 2
        err = capsys.readouterr().err
        assert needle in err and err.count("\n") == 1


@pytest.mark.slow
def test_multiple_shooting_finds_the_double_integrator_optimum():
    """Seeded by a safe controller 50 % slower, the solve lands on the exact bang-bang time."""
    from safe_rl.price_of_safety.time_optimal import minimum_time_solve, replay_entry_time

    di = DoubleIntegrator()
    exact = double_integrator_time_optimal(di)["to_goal"]
    r = minimum_time_solve(di, w=0.311)
    assert r.converged and r.seed_time > 2.9
    # piecewise-constant torques on a 0.1 s-scaled grid: at most a few ms above the true optimum
    assert exact - 1e-6 <= r.end_time < exact + 5e-3
    assert max(abs(u) for u in r.torques) <= di.params.u_max
    # the replay is independent of the transcription: the same torques, integrated by scipy
    assert replay_entry_time(di, np.array(r.torques), r.transcribed_time * (1 + 1e-6)) == pytest.approx(r.end_time)
    # a coarser transcription (the seed resampled onto 12 intervals) still converges, a little slower
    coarse = minimum_time_solve(di, w=0.311, intervals=12)
    assert coarse.converged and coarse.intervals == 12 and exact - 1e-6 <= coarse.end_time < exact + 5e-2
