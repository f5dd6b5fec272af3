"""The gymnasium adapter and the ``safe-rl`` command line."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import safe_rl  # noqa: F401  (registers safe_rl/Pendulum-v0)
import reference
from safe_rl.cli import main


def test_gym_env_passes_the_checker():
    env = gym.make("safe_rl/Pendulum-v0")
    check_env(env.unwrapped, skip_render_check=True)


def test_a_float32_gym_env_passes_the_checker_and_ends_when_the_float64_one_does():
    """float32 spaces, observations and actions; the trial (integrated in float64) ends alike."""
    single = gym.make("safe_rl/Pendulum-v0", dtype="float32").unwrapped
    check_env(single, skip_render_check=True)
    assert single.observation_space.dtype == np.float32 and single.action_space.dtype == np.float32
    ends = []
    for dtype in ("float32", "float64"):
        env = gym.make("safe_rl/Pendulum-v0", dtype=dtype).unwrapped
        obs, _ = env.reset(seed=0)
        for _ in range(200):
            obs, _, terminated, truncated, info = env.step(np.array([0.225], dtype=dtype))
            assert obs.dtype == np.dtype(dtype) and not info["lyapunov_violation"]
            if terminated or truncated:
                break
        assert terminated
        ends.append(info["time"])
    assert abs(ends[0] - ends[1]) < 1e-3
    with pytest.raises(ValueError, match="dtype must be float32 or float64"):
        gym.make("safe_rl/Pendulum-v0", dtype="int8")


def test_gym_env_sanitizes_and_reports():
    env = gym.make("safe_rl/Pendulum-v0").unwrapped
    obs, info = env.reset(seed=1)
    assert np.allclose(obs, [-math.pi, 0.0]) and info["time"] == 0.0
    obs, reward, terminated, truncated, info = env.step(np.array([math.nan]))
    assert reward == -1.0 and not terminated and not truncated
    assert info["action_corrected"] and not info["lyapunov_violation"]
    assert info["time"] == pytest.approx(0.25)


def test_evaluate_json_matches_scipy(capsys):
    assert main(["evaluate", "--system", "pendulum", "--w", "0.225", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    expected = reference.constant_w_end_time(0.225, rtol=1e-9, atol=1e-11)
    assert abs(out["end_time"] - expected) < 0.01
    assert out["violations"] == 0 and out["corrections"] == 0
    assert out["steps"] == math.ceil(out["end_time"] / 0.25)
    assert out["min_lyapunov"] <= 1e-3


@pytest.mark.slow
def test_evaluate_text_and_plot(tmp_path, capsys):
    png = tmp_path / "rollout.png"
    assert main(["evaluate", "--w", "1e9", "--plot", str(png), "--integrator", "rk4"]) == 0
    text = capsys.readouterr().out
    assert "end_time" in text and "corrections   " in text
    assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"


def test_console_script_help_and_bad_input():
    ok = subprocess.run([sys.executable, "-m", "safe_rl.cli", "--help"], capture_output=True, text=True)
    assert ok.returncode == 0 and "evaluate" in ok.stdout
    bad = subprocess.run([sys.executable, "-m", "safe_rl.cli", "evaluate", "--w", "abc"], capture_output=True,
                         text=True)
    assert bad.returncode == 2 and "invalid float value" in bad.stderr
    bad = subprocess.run([sys.executable, "-m", "safe_rl.cli", "evaluate", "--w", "0.2", "--substeps", "0"],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "substeps" in bad.stderr and "Traceback" not in bad.stderr


@pytest.mark.slow
def test_reproduce_quick_writes_table_and_figures(tmp_path):
    """`safe-rl reproduce --quick` end to end, into a storage URI: every artefact, zero violations."""
    out = tmp_path / "rep"
    assert main(["reproduce", "--quick", "--out", f"file://{out}", "--no-progress", "--workers", "1"]) == 0
    for name in ("table1.csv", "table1.md", "fig2.png", "fig3.png", "fig4.png", "timings.json"):
        assert (out / name).stat().st_size > 0, name  # pushed to the URI ...
    assert all((out / c / "records.npz").is_file() for c in ("sarsa1", "sarsa2", "sarsa3", "sarsa4", "cacla"))
    assert list(out.glob("*/checkpoint.pt"))  # ... with the checkpoints the tasks pushed
    assert not list(out.rglob("*.partial"))
    rows = (out / "table1.csv").read_text().splitlines()
    assert rows[0].startswith("experiment,runs,end_time_mean")
    assert [r.split(",")[0] for r in rows[1:]] == ["sarsa1", "sarsa2", "sarsa3", "sarsa4", "cacla"]
    assert all(r.split(",")[-1] == "0" for r in rows[1:])  # violations
    md = (out / "table1.md").read_text()
    assert "constant w = 1·u_max" in md and "37.99" in md
    assert "(lower bound) | – | 8.89 |" in md  # the price-of-safety rows
    # the safe family's ceiling lies between the energy lower bound and the best baseline (19.08 s);
    # a quick run leaves the time-optimal rows out (tests/test_price_of_safety.py checks them)
    ceiling = float(md.split("(w chosen per decision) (achieved) | – | ")[1].split(" ")[0])
    assert 8.89 < ceiling <= 19.09 and "extremal scan" not in md
    cells = {line.replace("\\|", "").count("|") for line in md.splitlines()}
    assert cells == {11}  # every row has the header's ten cells (escaped pipes do not split)
    # a resumed suite adds the earlier sessions' training time, read back from this file
    from safe_rl.reproduction.reproduce import _earlier_train_seconds

    assert _earlier_train_seconds(out) == json.loads((out / "timings.json").read_text())["train_seconds"] > 0
    (out / "timings.json").write_text("{not json")
    assert _earlier_train_seconds(out) == 0.0  # unreadable: ignored with a warning, nothing overwritten yet
    assert _earlier_train_seconds(tmp_path / "nowhere") == 0.0


def test_plot_cli_writes_a_learning_curve(tmp_path, capsys):
    import torch

    from safe_rl.cli import main
    from safe_rl.training.records import TrialRecords

    rec = TrialRecords.empty(3, 4, 10, "cpu")
    rec.end_time[:] = torch.tensor([5.0, 4.0, 3.0, 2.5], dtype=torch.float64)
    path = tmp_path / "run" / "records.npz"
    path.parent.mkdir()
    rec.save_npz(path)
    png = tmp_path / "curve.png"
    assert main(["plot", str(path), "--out", str(png), "--ref", "best constant w=2.91"]) == 0
    assert png.stat().st_size > 1000 and "last trial 2.500 s" in capsys.readouterr().out
    assert main(["plot", str(path), "--out", str(png), "--ref", "no-number"]) == 2
    assert "LABEL=SECONDS" in capsys.readouterr().err
    junk = tmp_path / "junk.npz"
    junk.write_text("no")
    assert main(["plot", str(junk), "--out", str(png), "--overwrite"]) == 2
    assert "not a records file" in capsys.readouterr().err
    before = png.read_bytes()
    assert main(["plot", str(path), "--out", str(png)]) == 2  # an existing file is kept
    assert "--overwrite replaces it" in capsys.readouterr().err and png.read_bytes() == before
    assert main(["plot", str(path), "--out", str(tmp_path / "missing" / "c.png")]) == 2
    assert "no folder" in capsys.readouterr().err


def test_help_and_argument_errors_import_no_torch():
    """`safe-rl --help` answers at once: neither the CLI nor `import safe_rl` loads torch."""
    code = ("import sys, safe_rl, safe_rl.cli, gymnasium\n"
            "assert 'safe_rl/Pendulum-v0' in gymnasium.registry\n"
            "try:\n    safe_rl.cli.main(['--help'])\nexcept SystemExit as e:\n    assert e.code == 0\n"
            "try:\n    safe_rl.cli.main(['evaluate', '--w', 'abc'])\nexcept SystemExit as e:\n    assert e.code == 2\n"
            "assert 'torch' not in sys.modules, 'torch was imported'\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
