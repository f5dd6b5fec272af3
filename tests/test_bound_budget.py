"""`safe-rl bound` on a system of the user's: a time budget per row, the cross-check skipped unless
asked (and said so), a failed row saying why in one line."""

from __future__ import annotations

import json
import shutil
import signal
import sys
import threading
import time
from pathlib import Path

import pytest

import safe_rl.price_of_safety.table as pos
from safe_rl.cli import build_parser, main
from safe_rl.systems import DoubleIntegrator, make_system
from safe_rl.systems.registry import SYSTEMS

ROOT = Path(__file__).resolve().parent.parent
CHEAP = ["--grid", "3", "--directions", "64", "--family-values", "2"]


#: a spring–mass with a wide goal (trials of about 2 s), in a module that imports its neighbour
QUICK = """from my_module import SpringMass


class QuickSpring(SpringMass):
    max_steps = 60

    def __init__(self):
        super().__init__(goal_radius=0.8)
"""


@pytest.fixture
def user_system(tmp_path, monkeypatch):
    """examples/custom_system.py (a 2-D spring–mass) as ``my_module`` in the current folder, and
    ``quick_spring.py`` beside it; nothing imported or registered outlives the test."""
    shutil.copy(ROOT / "examples" / "custom_system.py", tmp_path / "my_module.py")
    (tmp_path / "quick_spring.py").write_text(QUICK)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("SAFE_RL_CACHE", str(tmp_path / "cache"))  # nothing cached from another test
    monkeypatch.setattr(sys, "path", list(sys.path))
    yield "quick_spring:QuickSpring"
    for name in ("my_module:SpringMass", "quick_spring:QuickSpring", "spring_mass"):
        SYSTEMS.pop(name, None)
    for module in ("my_module", "quick_spring"):
        sys.modules.pop(module, None)


def test_time_budget_interrupts_python_and_restores_the_signal():
    before = signal.getsignal(signal.SIGALRM)
    start = time.perf_counter()
    with pytest.raises(pos.OutOfTime):
        with pos.time_budget(0.05):
            while True:
                pass
    assert time.perf_counter() - start < 5
    assert signal.getsignal(signal.SIGALRM) is before and signal.getitimer(signal.ITIMER_REAL) == (0.0, 0.0)
    with pos.time_budget(None):  # no limit: nothing is armed
        assert signal.getitimer(signal.ITIMER_REAL) == (0.0, 0.0)
    seen = []
    worker = threading.Thread(target=lambda: seen.append(pos.time_budget(0.01).__enter__() is None))
    worker.start()  # another thread cannot take the signal: it runs unlimited instead of failing
    worker.join()
    assert seen == [True]


def test_only_systems_outside_the_package_get_a_budget_and_dopri5(user_system):
    mine = make_system(user_system)
    assert not pos.is_builtin(mine) and pos.default_integrator(mine).method == "dopri5"
    di = DoubleIntegrator()
    assert pos.is_builtin(di) and pos.default_integrator(di).method == "rk4"
    help_text = build_parser()._subparsers._group_actions[0].choices["bound"].format_help()
    assert f"{pos.USER_SYSTEM_BUDGET:g} for a system of your own" in " ".join(help_text.split())
    assert "--cross-check" in help_text and "--no-cross-check" in help_text
    with pytest.raises(ValueError, match="budget must be"):
        pos.price_of_safety(user_system, budget=-1.0)


@pytest.mark.long  # (tens of seconds: the long checks, which CI runs too)
def test_a_user_system_skips_the_cross_check_and_says_so(user_system, capsys):
    assert main(["bound", "--system", user_system, *CHEAP, "--json"]) == 0
    captured = capsys.readouterr()
    rows = {r["key"]: r for r in json.loads(captured.out)["rows"]}
    skipped = rows["time_optimal_cross_check"]
    assert skipped["kind"] == "skipped" and skipped["end_time"] is None and "--cross-check" in skipped["detail"]
    assert "zero_order_hold" not in rows
    assert rows["time_optimal"]["kind"] == "global optimum"
    assert rows["safe_family"]["kind"] == "achieved" and rows["best_constant"]["kind"] == "achieved"
    assert "multiple shooting skipped" in captured.err
    assert f"(budget {pos.USER_SYSTEM_BUDGET:g} s)" in captured.err
    assert main(["bound", "--system", user_system, *CHEAP, "--cross-check", "--intervals", "8", "--json"]) == 0
    rows = {r["key"]: r for r in json.loads(capsys.readouterr().out)["rows"]}
    assert rows["time_optimal_cross_check"]["kind"] == "achieved"  # run when asked
    assert rows["time_optimal"]["end_time"] <= rows["time_optimal_cross_check"]["end_time"] * 1.01
    assert rows["zero_order_hold"]["kind"] == "achieved"


def test_rows_out_of_time_fail_in_one_line_each_and_the_table_goes_on(user_system, capsys):
    assert main(["bound", "--system", user_system, *CHEAP, "--budget", "0.001"]) == 0
    captured = capsys.readouterr()
    lines = captured.out.splitlines()
    assert lines[0].startswith("price of safety, quick_spring:QuickSpring")
    body = lines[1:]
    assert len(body) == 4  # best constant, extremal scan, skipped shooting, safe family: one line each
    failed = [line for line in body if " failed " in line]
    assert len(failed) == 3 and all("stopped at its time budget of 0.001 s" in line for line in failed)
    assert captured.err.count("failed in") == 3
    with pytest.raises(SystemExit):
        main(["bound", "--system", user_system, "--budget", "abc"])
    assert main(["bound", "--system", user_system, "--budget", "-1"]) == 2
    assert "--budget must lie in [0, " in capsys.readouterr().err


def test_a_row_that_raises_is_a_failed_row_saying_why(user_system, monkeypatch, capsys):
    def broken(*_args, **_kwargs):
        raise ValueError("the safe controller never arrives\n(second line)")

    monkeypatch.setattr(pos, "best_constant_parameter", broken)
    messages = []
    rows = pos.price_of_safety(user_system, grid=3, family_values=2, time_optimal=False, progress=messages.append)
    by_key = {r.key: r for r in rows}
    assert by_key["best_constant"].kind == "failed"
    assert by_key["best_constant"].detail == "ValueError: the safe controller never arrives (second line)"
    assert by_key["safe_family"].kind == "achieved"  # the others still run (the family without w*)
    assert "best constant parameter: failed in" in "".join(messages)


@pytest.mark.long  # (tens of seconds: the long checks, which CI runs too)
def test_bound_on_a_two_dimensional_user_system_finishes_in_two_minutes_by_default(user_system, capsys):
    start = time.perf_counter()
    assert main(["bound", "--system", "my_module:SpringMass", "--json"]) == 0
    seconds = time.perf_counter() - start
    rows = {r["key"]: r for r in json.loads(capsys.readouterr().out)["rows"]}
    assert seconds <= 120, seconds
    assert rows["time_optimal_cross_check"]["kind"] == "skipped"
    assert all(r["kind"] in ("achieved", "global optimum", "skipped", "failed") for r in rows.values())
