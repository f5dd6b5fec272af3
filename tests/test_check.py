"""``safe-rl check`` / :func:`safe_rl.check_system`: the CLF conditions falsified before training.

Claims under test:

* the shipped systems, ``examples/custom_system.py``'s spring–mass and a user's attitude slew
  (``tests/attitude_system.py``) pass every check, the cart-pole's descent by its interval proof;
* a broken variant of each is refused by the check it breaks, and the counterexample it reports
  really violates the condition, recomputed here by hand (not by the checker's code);
* ``safe-rl check`` exits 0 / 1 / 2; ``train`` and ``sweep`` run the quick check first and train
  nothing (write nothing) when it fails, ``--no-check`` trains anyway, and ``train --strict``
  turns audit violations into exit status 1.
"""

from __future__ import annotations

import importlib.util
import json
import math
import sys
from pathlib import Path

import pytest
import torch

import safe_rl
from safe_rl.check import CHECKS, check_system
from safe_rl.cli import main
from safe_rl.systems import CartPole, DoubleIntegrator, Pendulum
from safe_rl.systems.clf_interval import admissible_interval
from safe_rl.systems.registry import SYSTEMS

TESTS = Path(__file__).resolve().parent
sys.path.insert(0, str(TESTS))  # the attitude system is a plug-in module of this folder
from attitude_system import AttitudeSlew, MisstatedAttitudeSlew, OverdrivenAttitudeSlew  # noqa: E402

sys.path.remove(str(TESTS))
F64 = torch.float64


def _spring_mass_module():
    """``examples/custom_system.py`` loaded as a user runs it (it registers ``spring_mass``)."""
    path = TESTS.parent / "examples" / "custom_system.py"
    spec = importlib.util.spec_from_file_location("example_custom_system", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


SpringMass = _spring_mass_module().SpringMass


def _row(values) -> torch.Tensor:
    return torch.tensor([values], dtype=F64)


# ---- the healthy systems pass ----------------------------------------------------------------------------
@pytest.mark.parametrize("make", [Pendulum, DoubleIntegrator, CartPole, SpringMass, AttitudeSlew],
                         ids=["pendulum", "double_integrator", "cart_pole", "spring_mass", "attitude"])
def test_the_shipped_and_user_systems_pass_every_check(make):
    report = check_system(make(), quick=True)
    assert report.passed, str(report)
    assert [r.name for r in report.results] == list(CHECKS)
    assert report["goal"].worst > 0 and math.isfinite(report["goal"].worst)
    assert report["descent"].method == ("proof" if make is CartPole else "sampled")


def test_the_full_form_passes_a_system_and_states_the_rate():
    report = safe_rl.check_system("double_integrator", seed=3)
    assert report.passed and not report.quick, str(report)
    assert report["descent"].measure == "max L̇ + 0.25·L"
    assert "9 of 9 constant w reach it" in report["goal"].detail


# ---- broken variants are refused, with a counterexample that really violates the condition ----------------
class UnderdescendingDoubleIntegrator(DoubleIntegrator):
    """States the rate α = 0.25, but its torques only keep ``L̇ ≤ 0`` (the interval built with α = 0)."""

    def _control(self, p, v, w):
        p00, p01, p10, p11 = self._p
        px0, px1 = p00 * p + p01 * v, p10 * p + p11 * v
        lo, hi, _ = admissible_interval(2 * px0 * v, 2 * px1, p * px0 + v * px1, 0.0, -self.params.u_max,
                                        self.params.u_max)
        return lo + w * (hi - lo)


class SignSlipPendulum(Pendulum):
    """``lyapunov_grad`` with the sign of its gravity term wrong."""

    def lyapunov_grad(self, x):
        grad = super().lyapunov_grad(x)
        return torch.stack((-grad[..., 0], grad[..., 1]), -1)


class UnclippedCartPole(CartPole):
    """The pumping law without its clip: forces beyond ``force_max``."""

    def _force(self, v, a, b, w):
        return -(w * v + a) / b.clamp_min(1e-12)


class NarrowBoxSpringMass(SpringMass):
    """A feature box too narrow in velocity for the trials."""

    feature_box = ((-1.6, 1.6), (-0.5, 0.5))


class ShortTrialAttitude(AttitudeSlew):
    """Trials of one second: no constant gain slews that fast."""

    max_steps = 4


class NarrowBoxAttitude(AttitudeSlew):
    def __init__(self) -> None:
        super().__init__()
        self.feature_box = ((-0.5, 0.5), (-0.7, 0.7))


def _true_rate(system, x, w):
    """``L̇`` at one state by hand: the exact derivative of ``L`` along the closed loop, by central
    differences of ``L`` on a short Euler segment (no gradient of the system's)."""
    xdot = system.closed_loop(x, w)
    h = 1e-6
    return (system.lyapunov(x + h * xdot) - system.lyapunov(x - h * xdot)) / (2 * h)


def test_a_gain_the_torque_cannot_hold_is_refused_where_l_rises():
    system = OverdrivenAttitudeSlew()
    report = check_system(system, quick=True)
    bad = report["descent"]
    assert not report.passed and not bad.passed and bad.worst > 0.1
    x, w = _row(bad.state), torch.tensor([[bad.w]], dtype=F64)
    assert bool(system.in_certified_set(x)[0]) and system.param_low <= bad.w <= system.param_high
    angle, rate = bad.state
    u = float(system.controller(x, w))
    assert rate * (u + system.stiffness * angle) == pytest.approx(bad.worst, rel=1e-9)  # L̇ = ω·(u + k·θ), J = 1
    assert float(_true_rate(system, x, w)) > 0.1
    assert abs(u) == system.u_max  # the clamp is what lets L rise
    assert [r.name for r in report.failures] == ["descent"]


def test_a_stated_rate_the_family_misses_is_refused():
    system = UnderdescendingDoubleIntegrator()
    bad = check_system(system, quick=True)["descent"]
    assert not bad.passed
    x, w = _row(bad.state), torch.tensor([[bad.w]], dtype=F64)
    assert bool(system.in_certified_set(x)[0]) and float(system.lyapunov(x)) > 0
    lyap = float(system.lyapunov(x))
    rate = float(_true_rate(system, x, w))
    assert rate + 0.25 * lyap > 1e-3 * lyap  # misses L̇ ≤ −α·L by far more than rounding
    assert check_system(DoubleIntegrator(), quick=True)["descent"].passed


def test_a_wrong_lyapunov_gradient_is_refused_at_a_state_where_it_is_wrong():
    system = SignSlipPendulum()
    bad = check_system(system, quick=True)["gradient"]
    assert not bad.passed and bad.worst > 0.1
    theta, theta_dot = bad.state
    true = (math.sin(theta), -theta_dot)  # ∂(2 − (1 + cos θ) − ½θ̇²)/∂(θ, θ̇)
    given = system.lyapunov_grad(_row(bad.state))[0].tolist()
    assert abs(given[0] - true[0]) > 0.1 * max(abs(true[0]), abs(true[1]))
    assert given[1] == pytest.approx(true[1])


def test_a_controller_beyond_its_force_bound_is_refused():
    system = UnclippedCartPole()
    report = check_system(system, quick=True)
    bad = report["torque_bounds"]
    assert not bad.passed
    x = _row(bad.state)
    force = float(system.controller(x, torch.tensor([[bad.w]], dtype=F64)))
    assert bool(system.in_certified_set(x)[0])
    assert abs(force) > system.params.force_max and abs(force) - system.params.force_max == pytest.approx(bad.worst)


@pytest.mark.parametrize("make", [NarrowBoxSpringMass, NarrowBoxAttitude], ids=["spring_mass", "attitude"])
def test_a_feature_box_the_trials_leave_is_refused(make):
    system = make()
    bad = check_system(system, quick=True)["feature_box"]
    assert not bad.passed and bad.worst > 0
    x = _row(bad.state)
    assert bool(system.in_certified_set(x)[0])  # a state a trial reached, inside the certified set ...
    outside = [not lo <= v <= hi for v, (lo, hi) in zip(bad.state, system.feature_box)]
    assert any(outside)  # ... and outside the box
    assert system.param_low <= bad.w <= system.param_high


def test_a_start_outside_the_stated_certified_set_is_refused():
    system = MisstatedAttitudeSlew()
    report = check_system(system, quick=True)
    bad = report["start"]
    assert not bad.passed and [r.name for r in report.failures] == ["start"]
    assert float(system.lyapunov(_row(bad.state))) > system.certified_level
    assert bad.worst == pytest.approx(float(system.lyapunov(_row(bad.state))) - system.certified_level)


def test_a_goal_no_constant_gain_reaches_in_time_is_refused():
    system = ShortTrialAttitude()
    bad = check_system(system, quick=True)["goal"]
    assert not bad.passed and bad.worst == math.inf
    assert float(system.goal_event(_row(bad.state))) > 0  # the closest state reached is still outside the goal


def test_an_unbounded_certified_set_and_a_raising_system_are_reported_not_crashed():
    class RateBlind(AttitudeSlew):  # L ignores the rate: {L ≤ L(start)} holds every rate
        def lyapunov(self, x):
            return 0.5 * self.stiffness * x[..., 0] ** 2

        def lyapunov_grad(self, x):
            return torch.stack((self.stiffness * x[..., 0], torch.zeros_like(x[..., 0])), -1)

    class WrongShape(AttitudeSlew):
        def controller(self, x, w):
            return super().controller(x, w).squeeze(-1)

    report = check_system(RateBlind(), quick=True)
    assert not report["start"].passed and "unbounded" in report["start"].detail
    report = check_system(WrongShape(), quick=True)
    assert not report["torque_bounds"].passed and "controller returned shape" in report["torque_bounds"].detail


# ---- the command line ------------------------------------------------------------------------------------
@pytest.fixture
def plugins(monkeypatch):
    monkeypatch.syspath_prepend(str(TESTS))
    before = set(SYSTEMS)
    yield "attitude_system"
    for name in set(SYSTEMS) - before:
        SYSTEMS.pop(name)


def test_check_command_exit_statuses(plugins, capsys):
    assert main(["check", "--system", f"{plugins}:AttitudeSlew", "--quick"]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"check of {plugins}:AttitudeSlew (quick") and out.count("\nok   ") == len(CHECKS)
    assert main(["check", "--system", f"{plugins}:OverdrivenAttitudeSlew", "--quick", "--json"]) == 1
    data = json.loads(capsys.readouterr().out)
    (bad,) = [c for c in data["checks"] if not c["passed"]]
    assert bad["name"] == "descent" and len(bad["state"]) == 2 and bad["w"] is not None
    assert main(["check", "--system", f"{plugins}:OverdrivenAttitudeSlew", "--quick"]) == 1
    line = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("FAIL")]
    assert len(line) == 1 and "descent" in line[0] and "angle=" in line[0] and ", w=" in line[0]
    assert main(["check", "--system", "no_such_system"]) == 2
    assert "unknown system 'no_such_system'" in capsys.readouterr().err
    assert main(["check", "--system", "attitude_system:NOT_THERE"]) == 2


CONFIG = ("name: slew\nalgorithm: cacla\nsystem: '{system}'\nruns: 1\ntrials: 2\ngamma: 0.9\n"
          "rbf: {{centers: [5, 5]}}\ncacla: {{sigma_start: 0.5, actor_init: 1.0}}\n"
          "integrator: {{method: rk4, substeps: 5, chunk: 5, compile: false}}\n")


def test_train_runs_the_quick_check_first_and_writes_nothing_when_it_fails(plugins, tmp_path, capsys):
    cfg = tmp_path / "slew.yaml"
    cfg.write_text(CONFIG.format(system=f"{plugins}:OverdrivenAttitudeSlew"))
    out = tmp_path / "runs"
    assert main(["train", str(cfg), "--out", str(out), "--no-progress"]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "nothing trained" in err and "FAIL descent" in err and "--no-check" in err
    assert not out.exists()
    sweep = tmp_path / "sweep.yaml"
    sweep.write_text("base: slew.yaml\nvary: {gamma: [0.5]}\n")
    assert main(["sweep", str(sweep), "--out", str(tmp_path / "sweep"), "--no-progress"]) == 1
    assert "FAIL descent" in capsys.readouterr().err and not (tmp_path / "sweep").exists()


def test_no_check_trains_a_broken_system_and_strict_fails_on_its_violations(plugins, tmp_path, capsys):
    cfg = tmp_path / "slew.yaml"
    cfg.write_text(CONFIG.format(system=f"{plugins}:MisstatedAttitudeSlew"))
    out = tmp_path / "runs"
    assert main(["train", str(cfg), "--out", str(out), "--no-progress", "--no-check", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["violations"] > 0 and Path(summary["records"]).is_file()
    argv = ["train", str(cfg), "--out", str(out), "--no-progress", "--no-check", "--overwrite", "--strict"]
    assert main(argv) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("safe-rl: --strict:") and "violations" in err


def test_strict_passes_a_run_without_violations(plugins, tmp_path, capsys):
    cfg = tmp_path / "slew.yaml"
    cfg.write_text(CONFIG.format(system=f"{plugins}:AttitudeSlew"))
    assert main(["train", str(cfg), "--out", str(tmp_path / "runs"), "--no-progress", "--strict", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["violations"] == 0
