"""The smaller points a new user met: YAML line numbers, why --trials >= 2, where train writes
without --out, the whole run's time after --resume, evaluate's help, paper columns only with a paper."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

import safe_rl.training
from safe_rl.cli import TRAIN_SECONDS_FILE, build_parser, main
from safe_rl.sweeps.report import has_paper, write_paper_fit, paper_fit, write_summary
from safe_rl.training import ConfigError, load_experiment

TINY = ("name: tiny\nalgorithm: cacla\nsystem: double_integrator\nruns: 1\ntrials: 2\ngamma: 0.9\n"
        "checkpoint_every: 1\nrbf: {centers: [5, 5]}\n"
        "integrator: {method: rk4, substeps: 20, chunk: 20, compile: false, native: false}\n")


@pytest.fixture
def tiny(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    path = tmp_path / "tiny.yaml"
    path.write_text(TINY)
    return path


def _help(command: str) -> str:
    return " ".join(build_parser()._subparsers._group_actions[0].choices[command].format_help().split())


def test_a_yaml_syntax_error_names_its_line_and_column(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\ncacla:\n  alpha_actor: [0.1\nrbf: {}\n")
    with pytest.raises(ConfigError, match=r"bad.yaml: not valid YAML at line 4, column 4: expected ',' or ']'"):
        load_experiment(bad)
    bad.write_text("name: x\n  gamma: 0.5\n")
    assert main(["train", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "line 2, column 8: mapping values are not allowed here" in err and err.count("\n") == 1


def test_trials_below_two_say_why(tiny, capsys):
    assert main(["train", str(tiny), "--trials", "1", "--out", "o", "--no-check"]) == 2
    err = capsys.readouterr().err
    assert "--trials: trials must lie in [2, " in err and "got 1" in err and "the greedy one" in err
    assert "at least 2" in _help("train")
    tiny.write_text(TINY.replace("trials: 2", "trials: 1"))
    with pytest.raises(ConfigError, match="exploration falls linearly"):
        load_experiment(tiny)


@pytest.mark.slow  # (a whole training run through the CLI)
def test_train_without_out_says_where_it_writes(tiny, capsys):
    assert main(["train", str(tiny), "--no-progress", "--json", "--no-check"]) == 0
    captured = capsys.readouterr()
    assert "safe-rl train: no --out given; writing to runs/tiny/" in captured.err
    assert (tiny.parent / "runs" / "tiny" / "records.npz").is_file()
    assert json.loads(captured.out)["records"] == str(Path("runs") / "tiny" / "records.npz")
    assert main(["train", str(tiny), "--no-progress", "--out", "elsewhere", "--no-check"]) == 0
    assert "no --out given" not in capsys.readouterr().err


@pytest.mark.slow  # (a whole training run through the CLI)
def test_the_summary_after_resume_is_the_whole_runs_time(tiny, monkeypatch, capsys):
    real_train = safe_rl.training.train

    def interrupted(cfg, **kwargs):  # a call that trains a few steps, then is interrupted (Ctrl-C)
        real_train(cfg, max_env_steps=3, **kwargs)
        raise KeyboardInterrupt

    monkeypatch.setattr(safe_rl.training, "train", interrupted)
    assert main(["train", str(tiny), "--out", "o", "--no-progress", "--no-check"]) == 130
    first = json.loads((tiny.parent / "o" / "tiny" / TRAIN_SECONDS_FILE).read_text())
    assert first["complete"] is True and first["seconds"] > 0
    monkeypatch.setattr(safe_rl.training, "train", real_train)
    capsys.readouterr()
    assert main(["train", str(tiny), "--out", "o", "--no-progress", "--no-check", "--resume", "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["seconds_whole_run_complete"] and s["seconds_whole_run"] >= first["seconds"] + s["seconds"] - 0.01
    assert main(["train", str(tiny), "--out", "o", "--no-progress", "--no-check", "--resume"]) == 0
    assert "(this call; " in (out := capsys.readouterr().out) and " s over the whole run)" in out
    record = tiny.parent / "o" / "tiny" / TRAIN_SECONDS_FILE
    record.write_text(json.dumps({"seconds": 7.5, "complete": False}))  # a call before was killed (-9)
    assert main(["train", str(tiny), "--out", "o", "--no-progress", "--no-check", "--resume"]) == 0
    assert "at least " in (out := capsys.readouterr().out) and "a call before it was killed" in out
    record.unlink()  # a run folder of an older version: nothing recorded
    assert main(["train", str(tiny), "--out", "o", "--no-progress", "--no-check", "--resume", "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["seconds_whole_run_complete"] is False
    record.write_text("{not json")
    assert main(["train", str(tiny), "--out", "o", "--no-progress", "--no-check", "--resume"]) == 0
    assert "the time before --resume is not known" in capsys.readouterr().out


def test_evaluate_help_names_no_pendulum_state():
    text = _help("evaluate")
    assert "θ" not in text and "named as the system names them" in text


def _row(point: str, base: str, paper: float | None) -> dict:
    return {"point": point, "base": base, "index": 0, "overrides": {}, "paper": paper, "values": {"gamma": 0.5},
            "mean": 3.0, "std": 0.1, "min": 2.9, "max": 3.1, "auc_mean": 4.0, "violations": 0, "corrections": 0,
            "truncated_all": 0, "runs": 2, "trials": 3, "seconds": 1.0, "curve": [4.0, 3.5, 3.0]}


def test_sweep_summaries_carry_the_papers_columns_only_with_a_paper(tmp_path):
    mine = [_row("mine-p000", "mine", None)]
    assert not has_paper(mine)
    write_summary(mine, ["gamma"], tmp_path)
    md = (tmp_path / "summary.md").read_text()
    assert "paper" not in md and "violations" in md
    with open(tmp_path / "summary.csv") as fh:
        head = next(csv.reader(fh))
    assert "paper" not in head and head[:3] == ["point", "base", "gamma"] and "seconds" in head
    write_paper_fit(paper_fit(mine, {}, 1), tmp_path)
    assert not (tmp_path / "paper_fit.md").exists()
    table1 = [_row("cacla-p000", "cacla", 20.5)]
    write_summary(table1, ["gamma"], tmp_path)
    assert "| paper (s) | ours / paper |" in (tmp_path / "summary.md").read_text()
    assert "0.146" in (tmp_path / "summary.md").read_text()  # 3.0 / 20.5
    with open(tmp_path / "summary.csv") as fh:
        assert "paper" in next(csv.reader(fh))
