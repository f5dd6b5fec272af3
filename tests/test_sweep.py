"""Sweeps: the file's points, strict keys and values, a tiny sweep on local Ray, kill -9 and resume."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from safe_rl.cli import main
from safe_rl.sweeps.spec import get_value, load_sweep, with_overrides
from safe_rl.training import ExperimentConfig

CONFIGS = Path(__file__).resolve().parent.parent / "configs"


def _sweep(tmp_path: Path, text: str, base: str = "cacla.yaml") -> Path:
    path = tmp_path / "sweep.yaml"
    path.write_text(f"base: {CONFIGS / base}\n" + text)
    return path


def test_points_of_vary_grid_and_random_in_order_without_duplicates(tmp_path):
    path = _sweep(tmp_path, "overrides: {runs: 2, trials: 4}\n"
                            "vary: {rbf.width_scale: [0.5, 2.0], gamma: [0.5]}\n"  # gamma 0.5: the base itself
                            "grid: {seed: [0, 1], rbf.normalize: [false]}\n"
                            "random: {samples: 3, seed: 7, space: {cacla.alpha_actor: {uniform: [0.05, 0.2]},"
                            " rbf.centers: {choice: [[17, 16], [34, 31]]}}}\n")
    sweep = load_sweep(path)
    overrides = [p.overrides for p in sweep.points]
    assert overrides[:5] == [{}, {"rbf.width_scale": 0.5}, {"rbf.width_scale": 2.0}, {"gamma": 0.5},
                             {"seed": 0, "rbf.normalize": False}]
    assert overrides[5] == {"seed": 1, "rbf.normalize": False}
    assert len(overrides) == 9 and all(0.05 <= o["cacla.alpha_actor"] <= 0.2 for o in overrides[6:])
    assert sweep.swept == ["rbf.width_scale", "gamma", "seed", "rbf.normalize", "cacla.alpha_actor", "rbf.centers"]
    assert [p.name for p in sweep.points][:2] == ["cacla-p000", "cacla-p001"]
    assert all(p.config.runs == 2 and p.config.trials == 4 for p in sweep.points)
    assert sweep.points[1].config.rbf.width_scale == 0.5 and sweep.points[0].config.rbf.width_scale == 1.0
    assert load_sweep(path).digest == sweep.digest  # the random samples are the seed's
    path.write_text(path.read_text().replace("seed: 7", "seed: 8"))
    assert load_sweep(path).digest != sweep.digest


def test_a_suite_as_base_sweeps_every_experiment(tmp_path):
    sweep = load_sweep(_sweep(tmp_path, "vary: {sarsa.tie_break: [first]}\n", base="table1.yaml"))
    names = [p.name for p in sweep.points]
    assert names[:2] == ["sarsa1-p000", "sarsa1-p001"] and names[-1] == "cacla-p000" and len(names) == 9
    assert sweep.same_as == {"cacla-p001": "cacla-p000"}  # a SARSA key: CACLA's base point stands in
    assert all(p.config.sarsa.tie_break == "first" for p in sweep.points if p.name.endswith("p001"))


def test_overrides_copy_the_config_and_reach_system_parameters():
    base = ExperimentConfig()
    out = with_overrides(base, {"rbf.centers": [3, 4], "system_params.taper": False, "cacla.actor_init": 1.0})
    assert base.rbf.centers == [34, 31] and base.system_params == {} and base.cacla.actor_init == 0.5
    assert out.rbf.centers == [3, 4] and out.system_params == {"taper": False} and out.cacla.actor_init == 1.0
    assert get_value(out, "system_params.taper") is False and get_value(base, "system_params.taper") is None


#: (sweep text after ``base:``, a word the error must contain)
BAD_SWEEPS = [
    ("vary: {rbf.widht_scale: [1.0]}\n", "rbf.widht_scale"),
    ("vary: {rbf: [1.0]}\n", "whole section"),
    ("vary: {name: [a]}\n", "names its points"),
    ("vary: {rbf.width_scale: []}\n", "non-empty list"),
    ("vary: {rbf.width_scale: 1.0}\n", "non-empty list"),
    ("vary: {rbf.width_scale: [.inf]}\n", "rbf.width_scale"),
    ("vary: {rbf.width_scale: [-1.0]}\n", "width_scale"),
    ("vary: {gamma: [abc]}\n", "gamma"),
    ("vary: {runs: [0]}\n", "runs"),
    ("vary: {system_params.masss: [1.0]}\n", "masss"),
    ("vary: {system_params.mass.x: [1.0]}\n", "system_params"),
    ("vary: {integrator.rtol: [1.0e+300]}\n", "rtol"),
    ("vary: [1, 2]\n", "vary"),
    ("grid: {seed: [0, -1]}\n", "seed"),
    ("grid: {seed: [0, 1], gamma: [1.5]}\n", "gamma"),
    ("grid: {seed: {uniform: [0, 1]}}\n", "grid.seed"),
    ("random: {samples: 2, space: {gamma: {normal: [0, 1]}}}\n", "random.space.gamma"),
    ("random: {samples: 2, space: {gamma: {uniform: [1, 0]}}}\n", "low < high"),
    ("random: {samples: 2, space: {gamma: {loguniform: [0, 1]}}}\n", "low must be > 0"),
    ("random: {samples: 2, space: {gamma: {uniform: [0, 2]}}}\n", "gamma"),
    ("random: {samples: 0, space: {gamma: {uniform: [0, 1]}}}\n", "random.samples"),
    ("random: {samples: 2, space: {}}\n", "random.space"),
    ("random: {samples: 2, sed: 1, space: {gamma: {uniform: [0, 1]}}}\n", "random.sed"),
    ("random: {samples: 2, space: {seed: {randint: [0.5, 3]}}}\n", "randint"),
    ("overrides: {trials: 1}\n", "trials"),
    ("overrides: {trails: 10}\n", "trails"),
    ("overrides: [trials]\n", "overrides"),
    ("grid: {seed: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9], runs: [1, 2, 3, 4, 5, 6, 7, 8, 9, 10],"
     " trials: [2, 3, 4, 5, 6, 7, 8, 9, 10, 11], gamma: [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0],"
     " cacla.actor_init: [0.1, 0.2]}\n", "combinations"),
    ("vary: {rbf.width_scale: [1.0]}\nvary: {gamma: [0.9]}\n", "duplicate key"),
    ("varry: {gamma: [0.9]}\n", "varry"),
]


@pytest.mark.parametrize("text,word", BAD_SWEEPS)
def test_bad_sweep_files_are_one_line_errors_naming_the_file(tmp_path, capsys, text, word):
    path = _sweep(tmp_path, text)
    out = tmp_path / "out"
    assert main(["sweep", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(path) in err and word in err, err
    assert not out.exists()


@pytest.mark.parametrize("text,word", [("", "base"), ("base: nowhere.yaml\n", "no such file"),
                                       ("base: [a]\n", "base")])
def test_a_missing_or_bad_base_is_named(tmp_path, capsys, text, word):
    path = tmp_path / "sweep.yaml"
    path.write_text(text or "vary: {gamma: [0.9]}\n")
    assert main(["sweep", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and word in err and "sweep.yaml" in err


TINY = ("overrides: {runs: 2, trials: 4, checkpoint_every: 2, integrator.compile: false, compile: false}\n"
        "vary: {rbf.width_scale: [2.0]}\ngrid: {seed: [3, 4]}\n")


@pytest.mark.long  # (local Ray: the cluster tests run the sweep command in the full suite)
def test_tiny_sweep_on_local_ray_tabulates_every_point(tmp_path, capsys):
    """Points train as Ray tasks; each gets records, a result and a summary row; then a rerun is refused."""
    path = _sweep(tmp_path, TINY)
    out = tmp_path / "out"
    assert main(["sweep", str(path), "--out", str(out), "--workers", "2", "--no-progress", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["point"] for r in rows] == ["cacla-p000", "cacla-p001", "cacla-p002", "cacla-p003"]
    assert [r["values"]["seed"] for r in rows] == [5, 5, 3, 4]  # cacla.yaml: seed 5
    assert all(r["violations"] == 0 and r["trials"] == 4 and r["runs"] == 2 for r in rows)
    # a point trained in a sweep has exactly the records of `train` on its config alone
    from safe_rl.training import train
    from safe_rl.training.records import TrialRecords

    sweep = load_sweep(path)
    alone = train(sweep.points[3].config, progress=False).records
    swept = TrialRecords.load_npz(out / "cacla-p003" / "records.npz")
    assert alone.end_time.equal(swept.end_time) and alone.corrections.equal(swept.corrections)
    csv = (out / "summary.csv").read_text().splitlines()
    assert csv[0].startswith("point,base,rbf.width_scale,seed,mean,std") and len(csv) == 5
    assert (out / "effects.png").stat().st_size > 0 and "| cacla-p001 | cacla | 2 |" in (out / "summary.md").read_text()
    # the folder holds a sweep: without --resume it is refused; a changed sweep is refused too
    assert main(["sweep", str(path), "--out", str(out), "--no-progress"]) == 2
    assert "--resume" in capsys.readouterr().err
    path.write_text(path.read_text().replace("[3, 4]", "[3, 5]"))
    assert main(["sweep", str(path), "--out", str(out), "--no-progress", "--resume"]) == 2
    assert "other points" in capsys.readouterr().err


@pytest.mark.long  # (tens of seconds: the long checks, which CI runs too)
def test_sweep_resumes_after_kill_9_with_finished_points_unchanged(tmp_path):
    """kill -9 of the driver: Ray ends its tasks (no orphan writes on), --resume trains only the rest."""
    path = _sweep(tmp_path, "overrides: {runs: 2, trials: 16, checkpoint_every: 1, integrator.compile: false, compile: false}\n"
                            "vary: {rbf.width_scale: [0.7, 2.0]}\n")
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "safe_rl.cli", "sweep", str(path), "--out", str(out), "--workers", "2",
           "--no-progress"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    names = [f"cacla-p00{i}" for i in range(3)]
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and not any((out / n / "result.json").exists() for n in names):
        assert proc.poll() is None, proc.stderr.read()
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = [n for n in names if (out / n / "result.json").exists()]
    assert 1 <= len(done) < len(names), "the sweep finished before it could be killed"
    before = {n: ((out / n / "result.json").read_bytes(), (out / n / "records.npz").read_bytes()) for n in done}
    # no worker trains on after its driver died: the unfinished checkpoints stop changing
    ckpts = [out / n / "checkpoint.pt" for n in names if n not in done and (out / n / "checkpoint.pt").exists()]
    time.sleep(2.0)
    stamps = [c.stat().st_mtime_ns for c in ckpts]
    time.sleep(1.5)
    assert [c.stat().st_mtime_ns for c in ckpts] == stamps
    res = subprocess.run(cmd + ["--resume", "--json"], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    rows = json.loads(res.stdout)
    assert [r["point"] for r in rows] == names and all(r["violations"] == 0 for r in rows)
    for n in done:
        assert before[n] == ((out / n / "result.json").read_bytes(), (out / n / "records.npz").read_bytes()), n
    assert os.path.getsize(out / "summary.csv") > 0


def test_explicit_points_and_a_list_of_bases(tmp_path):
    path = tmp_path / "sweep.yaml"
    path.write_text(f"base: [{CONFIGS / 'sarsa1.yaml'}, {CONFIGS / 'cacla.yaml'}]\n"
                    "points:\n  - {integrator.method: dopri5, integrator.rtol: 1.0e-7, integrator.atol: 1.0e-10}\n")
    sweep = load_sweep(path)
    assert [p.name for p in sweep.points] == ["sarsa1-p000", "cacla-p000"]
    assert all(p.config.integrator.rtol == 1e-7 and p.config.integrator.method == "dopri5" for p in sweep.points)
    assert sweep.swept == ["integrator.method", "integrator.rtol", "integrator.atol"]
    path.write_text(f"base: [{CONFIGS / 'cacla.yaml'}, {CONFIGS / 'cacla.yaml'}]\n")
    with pytest.raises(ValueError, match="distinct"):
        load_sweep(path)
    path.write_text(f"base: {CONFIGS / 'cacla.yaml'}\npoints: [{{integrator.rtol: 5.0}}]\n")
    with pytest.raises(ValueError, match="rtol"):
        load_sweep(path)


def test_many_points_share_envs_where_they_can_and_fill_the_cores():
    from safe_rl.execution.schedule import plan

    cfgs = [ExperimentConfig(name=f"s{i}", algorithm="sarsa", seed=i, runs=2) for i in range(12)]
    groups = [g for w in plan(cfgs, workers=2) for g in w]
    assert len(groups) == 2 and sorted(len(g) for g in groups) == [6, 6]
    mixed = cfgs[:9] + [ExperimentConfig(name="c", algorithm="cacla")]
    assert sorted(len(g) for w in plan(mixed, workers=2) for g in w) == [1, 9]


def test_a_key_of_the_other_algorithm_trains_nothing_new(tmp_path):
    sweep = load_sweep(_sweep(tmp_path, "vary: {cacla.actor_init: [1.0], sarsa.q_init: [-2.0]}\n", base="table1.yaml"))
    names = [p.name for p in sweep.points]
    assert "cacla-p001" in names and "sarsa1-p001" not in names and "sarsa1-p002" in names
    assert "cacla-p002" not in names and sweep.same_as["cacla-p002"] == "cacla-p000"
    assert sweep.same_as["sarsa3-p001"] == "sarsa3-p000" and sweep.indices == 3


def test_paper_fit_ranks_points_by_squared_relative_error():
    from safe_rl.sweeps.report import paper_fit

    def row(base, i, mean, paper, **overrides):
        return {"point": f"{base}-p{i:03d}", "base": base, "index": i, "mean": mean, "paper": paper,
                "overrides": overrides}

    rows = [row("a", 0, 10.0, 10.0), row("b", 0, 30.0, 20.0),
            row("a", 1, 11.0, 10.0, x=1), row("b", 1, 19.0, 20.0, x=1),
            row("a", 2, 25.0, 10.0, x=2)]  # b's point 2 is its base point
    fits = paper_fit(rows, {"b-p002": "b-p000"}, 3)
    assert [f["index"] for f in fits] == [1, 0, 2]
    assert fits[0]["sse"] == pytest.approx(0.1**2 + 0.05**2) and fits[0]["paper_order"] and fits[0]["fastest"] == "a"
    assert fits[2]["means"] == {"a": 25.0, "b": 30.0} and fits[2]["max_abs"] == pytest.approx(1.5)
    assert fits[1]["overrides"] == {} and fits[0]["overrides"] == {"x": 1}
    assert paper_fit([row("a", 0, 1.0, None)], {}, 1) == []


def test_trial_metrics_keep_what_the_progress_line_shows():
    from safe_rl.execution.engine import TrialMetrics

    m = TrialMetrics(window=2)
    for trial, (end, viol, corr) in enumerate([(30.0, 0, 5), (float("nan"), 1, 0), (20.0, 0, 2), (10.0, 0, 1)]):
        for field, value in (("end_time", end), ("violations", viol), ("corrections", corr), ("ret", -3.0)):
            m.log_scalar(f"run0/{field}", value, step=trial + 1)
    assert m.as_dict() == {"end_time": 15.0, "violations": 1, "corrections": 8}  # the last two finite end-times
    assert TrialMetrics().as_dict()["end_time"] is None


@pytest.mark.parametrize("address,word", [("127.0.0.1:1", "no Ray cluster answers"), ("nonsense", "expected auto")])
def test_a_bad_address_is_one_line_and_writes_nothing(tmp_path, capsys, address, word):
    path = _sweep(tmp_path, TINY)
    out = tmp_path / "out"
    for cmd in (["sweep", str(path), "--out", str(out)], ["reproduce", "--quick", "--out", str(out)]):
        assert main([*cmd, "--address", address, "--no-progress"]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and word in err and address in err
        assert not out.exists()


def test_work_alongside_the_groups_runs_in_a_thread_with_one_torch_thread_and_raises_after():
    """The driver's own work (the reference rows) runs while the groups train; its error is not lost."""
    import threading

    from safe_rl.execution.engine import _Alongside

    seen = {}

    def work():
        seen["thread"], seen["torch_threads"] = threading.current_thread().name, torch.get_num_threads()

    side = _Alongside(work, one_thread=True)
    side.join()
    assert seen == {"thread": "safe_rl-alongside", "torch_threads": 1}

    def fails():
        raise KeyError("bounds")

    side = _Alongside(fails, one_thread=False)
    with pytest.raises(KeyError, match="bounds"):
        side.join()


@pytest.mark.slow
def test_run_groups_does_the_work_alongside_even_with_nothing_to_train():
    from safe_rl.execution.engine import run_groups

    calls = []
    assert run_groups([], [], progress=False, alongside=[lambda: calls.append(1), lambda: calls.append(2)]) == []
    assert calls == [1, 2]  # in their order

    def fails():
        raise KeyError("extremal scan")

    with pytest.raises(KeyError, match="extremal scan"):  # raised, and the job after it does not run
        run_groups([], [], progress=False, alongside=[fails, lambda: calls.append(3)])
    assert calls == [1, 2]


def test_side_jobs_take_a_core_first_once_the_longest_groups_run_then_only_when_no_group_waits():
    """The placement of the reproduction's reference rows (Table 1 on two cores: SARSA 1 + 2 and
    CACLA start; CACLA's core goes to the extremal scan, SARSA 3 + 4 waits for the next core; the
    rest of the rows wait until no group does)."""
    from safe_rl.execution.engine import side_job_may_start

    def may(first, free, started, groups=3, cores=2):
        return side_job_may_start(first=first, free=free, started=started, groups=groups, cores=cores)

    assert not may(True, free=1, started=1)  # the longest groups are not all running yet
    assert may(True, free=1, started=2)  # the first core free once they run
    assert not may(True, free=0, started=2) and not may(False, free=0, started=3)  # no core free
    assert not may(False, free=1, started=2)  # a group waits: it takes the core
    assert may(False, free=1, started=3)
    assert may(True, free=2, started=0, groups=0)  # nothing to train


def _dies_in_a_worker(driver_pid: int, **params):
    """A system factory that kills the process building it, unless that is the driver."""
    if os.getpid() != driver_pid:
        os._exit(1)
    from safe_rl.systems import Pendulum

    return Pendulum(**params)


@pytest.mark.long  # (local Ray and a dying worker: the long checks, which CI runs)
def test_a_group_whose_process_dies_more_often_than_retried_is_one_cluster_error(tmp_path):
    """Ray retries a group whose worker dies; with the retries spent, ClusterError names what is
    unfinished (here: the one group) and the cause, and nothing is raised as Ray's traceback."""
    import functools

    from safe_rl.execution.engine import run_groups
    from safe_rl.execution.faults import ClusterError
    from safe_rl.systems.registry import SYSTEMS

    SYSTEMS["dies_in_a_worker"] = functools.partial(_dies_in_a_worker, os.getpid())
    try:
        cfg = ExperimentConfig(name="doomed", algorithm="sarsa", system="dies_in_a_worker", runs=1, trials=2,
                               compile=False)
        with pytest.raises(ClusterError) as err:
            run_groups([[cfg]], [tmp_path / "doomed" / "checkpoint.pt"], progress=False, cpus=1, retries=1)
        message = str(err.value)
        assert "group doomed was lost 2 times" in message and "unfinished: doomed" in message
        assert "--resume" in message and len(message.splitlines()) == 1
    finally:
        del SYSTEMS["dies_in_a_worker"]
