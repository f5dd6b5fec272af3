"""Search files (``search:``) on Ray Tune: strict parsing, the CLI, and a tiny Optuna + ASHA search."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from safe_rl.cli import main
from safe_rl.sweeps.search import SampleReporter, savings, write_best
from safe_rl.sweeps.search_spec import load_search
from safe_rl.sweeps.spec import load_sweep
from safe_rl.training import ConfigError, TrialRecords, load_experiment, train

REPO = Path(__file__).resolve().parents[1]
CACLA = REPO / "configs" / "cacla.yaml"

GOOD = {
    "base": str(CACLA),
    "overrides": {"runs": 1, "trials": 6, "compile": False, "integrator.compile": False},
    "search": {
        "space": {"rbf.width_scale": {"loguniform": [0.5, 2.0]}, "cacla.actor_init": {"uniform": [-0.5, 1.0]}},
        "metric": {"window": 3},
        "samples": 6,
        "algorithm": "optuna",
        "startup": 3,
        "scheduler": {"asha": {"grace_trials": 2, "reduction_factor": 3}},
        "seed": 0,
    },
}


def _write(folder: Path, data: dict, name: str = "search.yaml") -> Path:
    path = folder / name
    path.write_text(json.dumps(data))  # JSON is YAML
    return path


def _with(change: dict, search: dict | None = None, drop: tuple[str, ...] = ()) -> dict:
    data = {**GOOD, **change, "search": {**GOOD["search"], **(search or {})}}
    for key in drop:
        data["search"].pop(key)
    return data


def test_good_file_loads(tmp_path):
    spec = load_search(_write(tmp_path, GOOD))
    assert spec.trials == 6 and spec.base.runs == 1 and spec.window == 3 and spec.samples == 6
    assert spec.space["rbf.width_scale"] == ("loguniform", [0.5, 2.0])
    assert spec.asha.grace_trials == 2 and spec.asha.reduction_factor == 3.0
    assert spec.values({"rbf.width_scale": 1.0, "cacla.actor_init": np.float64(0.5)}) == \
        {"rbf.width_scale": 1.0, "cacla.actor_init": 0.5}
    with pytest.raises(ConfigError, match="choice index"):
        load_search(_write(tmp_path, _with({}, {"space": {"rbf.normalize": {"choice": [True, False]}}}),
                           "choice.yaml")).values({"rbf.normalize": 2})
    assert load_search(_write(tmp_path, GOOD, "again.yaml")).digest == spec.digest  # what it runs, not where
    assert load_search(_write(tmp_path, _with({}, {"seed": 1}), "seed.yaml")).digest != spec.digest


BAD = [
    (_with({"foo": 1}), "unknown key 'foo'"),
    (_with({"vary": {"gamma": [0.5]}}), "search: cannot be combined with vary"),
    (_with({"random": {"samples": 1, "space": {"gamma": {"uniform": [0.5, 0.9]}}}}), "cannot be combined with random"),
    (_with({"base": [str(CACLA)]}), "base: a search has one base experiment"),
    (_with({"base": str(REPO / "configs" / "table1.yaml")}), "is a suite"),
    (_with({"base": "nope.yaml"}), "base: no such file"),
    (_with({"overrides": {"runs": 0}}), "overrides: runs must lie in"),
    (_with({"overrides": {"rbf.nope": 1}}), "unknown key 'rbf.nope'"),
    (_with({}, {"foo": 1}), "unknown key 'search.foo'"),
    (_with({}, drop=("space",)), "search.space: missing"),
    (_with({}, {"space": {}}), "search.space: name at least one key"),
    (_with({}, {"space": {"rbf.nope": {"uniform": [0.5, 2.0]}}}), "search.space.rbf.nope: unknown key 'rbf.nope'"),
    (_with({}, {"space": {"gamma": {"normal": [0.5, 0.9]}}}), "search.space.gamma: expected one of"),
    (_with({}, {"space": {"gamma": {"uniform": [0.9, 0.5]}}}), "search.space.gamma.uniform: expected [low, high]"),
    (_with({}, {"space": {"gamma": {"uniform": [0.5, 1.5]}}}), "search.space.gamma: 1.5: "),
    (_with({}, {"space": {"rbf.width_scale": {"loguniform": [0.0, 2.0]}}}), "search.space.rbf.width_scale.loguniform"),
    (_with({}, {"space": {"seed": {"uniform": [0, 10]}}}), "search.space.seed: seed: expected an integer"),
    (_with({}, {"space": {"rbf.centers": {"choice": [[34, 31], [5]]}}}), "search.space.rbf.centers: [5]: "),
    (_with({}, {"space": {"trials": {"randint": [2, 10]}}}), "search.space.trials: trials is the search's unit"),
    (_with({}, {"space": {"sarsa.alpha": {"uniform": [0.1, 0.5]}}}), "search.space.sarsa.alpha: the base experiment's algorithm is cacla"),
    (_with({}, {"space": {"name": {"choice": ["a", "b"]}}}), "name: a sweep names its points itself"),
    (_with({}, drop=("metric",)), "search.metric: missing"),
    (_with({}, {"metric": {"window": 0}}), "search.metric.window: expected an integer in [1, 6]"),
    (_with({}, {"metric": {"window": 7}}), "search.metric.window: expected an integer in [1, 6]"),
    (_with({}, {"metric": {"window": 3, "mean": True}}), "unknown key 'search.metric.mean'"),
    (_with({}, {"metric": {}}), "search.metric.window: missing"),
    (_with({}, drop=("samples",)), "search.samples: missing"),
    (_with({}, {"samples": 0}), "search.samples: expected an integer in [1, 10000]"),
    (_with({}, {"samples": "8"}), "search.samples: expected an integer"),
    (_with({}, {"samples": True}), "search.samples: expected an integer"),
    (_with({}, {"algorithm": "hyperopt"}), "search.algorithm: expected one of ['random', 'optuna']"),
    (_with({}, {"algorithm": "random"}), "search.startup: only algorithm optuna"),
    (_with({}, {"startup": 0}), "search.startup: expected an integer in [1, 10000]"),
    (_with({}, {"scheduler": "asha"}), "search.scheduler: expected none or {asha:"),
    (_with({}, {"scheduler": {"asha": {"grace_trials": 6}}}), "search.scheduler.asha.grace_trials: expected an integer in [1, 5]"),
    (_with({}, {"scheduler": {"asha": {}}}), "search.scheduler.asha.grace_trials: missing"),
    (_with({}, {"scheduler": {"asha": {"grace_trials": 2, "reduction_factor": 1}}}),
     "search.scheduler.asha.reduction_factor: expected a number in (1, 100]"),
    (_with({}, {"scheduler": {"asha": {"grace_trials": 2, "brackets": 2}}}), "unknown key 'search.scheduler.asha.brackets'"),
    (_with({}, {"seed": -1}), "search.seed: expected an integer in [0, 4294967295]"),
]


@pytest.mark.parametrize("data, message", BAD, ids=[m for _, m in BAD])
def test_bad_search_file_is_one_line_naming_file_and_key(tmp_path, data, message):
    path = _write(tmp_path, data)
    with pytest.raises(ConfigError) as err:
        load_search(path)
    text = str(err.value)
    assert message in text and "\n" not in text
    assert str(path) in text or "no such file" in text or "suite" in text  # the base's own file is named


def test_a_search_file_is_not_a_list_of_points(tmp_path):
    with pytest.raises(ConfigError, match=r"search\.yaml: search: this file searches with Ray Tune"):
        load_sweep(_write(tmp_path, GOOD))
    with pytest.raises(ConfigError, match=r"search\.yaml: search: cannot be combined with vary, grid"):
        load_sweep(_write(tmp_path, {**GOOD, "vary": {"gamma": [0.5]}, "grid": {"seed": [0, 1]}}))


def test_cli_refuses_bad_files_and_resume_before_ray(tmp_path, capsys):
    bad = _write(tmp_path, _with({}, {"samples": 0}), "bad.yaml")
    assert main(["sweep", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "bad.yaml" in err and "search.samples" in err
    good = _write(tmp_path, GOOD)
    assert main(["sweep", str(good), "--out", str(tmp_path / "o"), "--resume"]) == 2
    assert "a search does not resume" in capsys.readouterr().err
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("")
    assert main(["sweep", str(good), "--out", str(tmp_path / "full"), "--no-check"]) == 2
    assert "is not empty" in capsys.readouterr().err
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "search.json").write_text("{}")
    assert main(["sweep", str(good), "--out", str(tmp_path / "old"), "--no-check"]) == 2
    assert "holds a search already" in capsys.readouterr().err
    assert main(["sweep", str(good), "--out", f"file://{tmp_path / 'full'}", "--no-check"]) == 2
    assert f"--out file://{tmp_path / 'full'} is not empty" in capsys.readouterr().err  # the URI, not a mirror
    assert not (tmp_path / "o").exists()


def test_reporter_counts_each_training_trial_once_every_run_has_it():
    reports = []
    r = SampleReporter(runs=2, window=2, decision_interval=0.25, report=reports.append, until=2)
    for field, value in (("end_time", 10.0), ("steps", 40), ("violations", 0), ("corrections", 3)):
        r.log_scalar(f"run0/{field}", value, step=1)
        r.log_scalar(f"run0/{field}", value, step=2)  # lane 0 is a trial ahead
    assert reports == []
    for field, value in (("end_time", float("nan")), ("steps", 160), ("violations", 0), ("corrections", 1)):
        r.log_scalar(f"run1/{field}", value, step=1)
    assert reports == [{"trials": 1, "end_time": 25.0, "violations": 0, "corrections": 4, "lane_steps": 200}]
    r.log_scalar("run1/ret", -5.0, step=2)  # fields it does not need are left alone
    assert len(reports) == 1


def test_savings_and_best_yaml_without_ray(tmp_path):
    spec = load_search(_write(tmp_path, GOOD))
    rows = [{"sample": f"cacla-s{i:03d}", "values": {"rbf.width_scale": 1.0 + i / 10, "cacla.actor_init": 0.1 * i},
             "end_time": 30.0 - i, "trials": 6 if i < 2 else 2, "stopped_early": i >= 2, "lane_steps": 100}
            for i in range(6)]
    s = savings(spec, rows)
    assert s["trials_saved"] == 6 * 6 - (2 * 6 + 4 * 2) == 16 and s["stopped_early"] == 4
    assert s["line"].startswith("ASHA stopped 4 of 6 samples early: 20 of 36 training trials ran, 16 saved (44%)")
    cfg = write_best(spec, rows[1], tmp_path / "best.yaml")
    assert load_experiment(tmp_path / "best.yaml") == cfg == spec.config(rows[1]["values"], name="cacla-s001")


def _reports(tune_dir: Path, trial: str) -> int:
    with open(tune_dir / trial / "progress.csv") as fh:
        return sum(1 for _ in csv.DictReader(fh))


@pytest.mark.long  # (a Tune run: with the long checks, which CI runs)
def test_optuna_asha_search_trains_what_train_does(tmp_path, capsys):
    """Into a file:// URI, one sample at a time (then seeded TPE and ASHA decide the same on every run)."""
    path = _write(tmp_path, GOOD)
    out = tmp_path / "out"
    assert main(["sweep", str(path), "--out", f"file://{out}", "--workers", "1", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    rows, best, saved = result["rows"], result["best"], result["savings"]
    spec = load_search(path)
    assert [r["sample"] for r in rows] == [f"cacla-s{i:03d}" for i in range(spec.samples)]
    assert all(r["violations"] == 0 for r in rows)
    stopped = [r for r in rows if r["stopped_early"]]
    assert stopped and all(r["trials"] < spec.trials for r in stopped)
    assert all(r["trials"] == spec.trials for r in rows if not r["stopped_early"])
    # measured: each report Tune logged is one training trial that ran
    assert all(_reports(out / "tune" / "search", r["tune_trial"]) == r["trials"] for r in rows)
    assert saved["trials_saved"] == spec.samples * spec.trials - sum(r["trials"] for r in rows) > 0
    assert saved["stopped_early"] == len(stopped)
    assert saved["line"] in (out / "search.md").read_text()
    with open(out / "search.csv") as fh:
        table = list(csv.DictReader(fh))
    assert [int(r["trials"]) for r in table] == [r["trials"] for r in rows]
    # best.yaml: the finished sample of lowest metric, loadable to the same config
    finished = [r for r in rows if not r["stopped_early"]]
    assert best["end_time"] == min(r["end_time"] for r in finished)
    cfg = load_experiment(out / "best.yaml")
    assert cfg == spec.config(best["values"], name=best["sample"])
    # the search trains the same thing as train on the config alone, bit for bit
    alone = train(cfg, progress=False)
    searched = TrialRecords.load_npz(out / best["records"])
    assert torch.equal(searched.end_time.view(torch.int64), alone.records.end_time.view(torch.int64))
    assert int(alone.records.steps.sum()) == best["lane_steps"]
    assert json.loads((out / "search.json").read_text())["digest"] == spec.digest


@pytest.mark.long  # (a Tune run of its own)
def test_random_search_without_scheduler_trains_every_sample(tmp_path):
    from safe_rl.sweeps import run_search

    data = _with({"overrides": {**GOOD["overrides"], "trials": 3}},
                 {"samples": 2, "algorithm": "random", "scheduler": "none", "metric": {"window": 3}}, drop=("startup",))
    out = run_search(_write(tmp_path, data), tmp_path / "out", workers=1, progress=False)
    assert [r["trials"] for r in out["rows"]] == [3, 3]
    assert out["savings"]["trials_saved"] == 0 and out["savings"]["line"].startswith("no scheduler: all 2 samples")
    for r in out["rows"]:
        assert 0.5 <= r["values"]["rbf.width_scale"] <= 2.0 and -0.5 <= r["values"]["cacla.actor_init"] <= 1.0
        assert (tmp_path / "out" / r["records"]).is_file()


@pytest.mark.long  # (a Tune run of its own)
def test_a_sample_the_config_refuses_stops_the_search_with_its_error(tmp_path, capsys):
    # both ends of the range are valid (multiples of integrator.chunk, 5), the value drawn inside is not
    data = _with({"overrides": {**GOOD["overrides"], "trials": 2}},
                 {"space": {"integrator.substeps": {"randint": [35, 40]}}, "samples": 1, "algorithm": "random",
                  "scheduler": "none", "metric": {"window": 1}, "seed": 3}, drop=("startup",))
    path = _write(tmp_path, data)
    assert main(["sweep", str(path), "--out", str(tmp_path / "out"), "--workers", "1", "--no-progress"]) == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last == (f"safe-rl: error: {path}: sample (integrator.substeps=39): integrator.substeps (39) must be a "
                    "positive multiple of chunk (5)")
