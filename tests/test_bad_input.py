"""Malformed configs and command lines: one line on stderr naming the file, exit 2, nothing written."""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import signal
import socket
import stat
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
import torch

from safe_rl.cli import main

#: (config text, a word the error must contain)
BAD_CONFIGS = [
    ("name: a\nname: b\n", "duplicate key 'name'"),
    ("cacla:\n  alpha_actor: 0.1\n  alpha_actor: 0.2\n", "duplicate key 'alpha_actor'"),
    ("a: &x [1, 2]\nb: *x\n", "aliases"),
    ("runz: 3\n", "runz"),
    ("cacla: {alpha_actr: 0.1}\n", "cacla.alpha_actr"),
    ("system_params: {masss: 2}\n", "masss"),
    ("system_params: {mass: -1.0}\n", "system_params: mass"),
    ("system_params: {mass: .nan}\n", "system_params.mass"),
    ("system_params: {mass: [1, 2]}\n", "system_params.mass"),
    ("system_params: [1, 2]\n", "system_params"),
    ("system: cart_pole\nsystem_params: {force_max: 20.0}\nrbf: {centers: [3, 3, 5, 3]}\n",
     "cannot be proved to keep L from rising"),
    ("system: nowhere\n", "system"),
    ("algorithm: ppo\n", "algorithm"),
    ("runs: 0\n", "runs"),
    ("runs: 100000000000000000000\n", "runs"),
    ("runs: 3.5\n", "runs"),
    ("runs: true\n", "runs"),
    ("trials: 1\n", "trials"),
    ("trials: 10000000000\n", "trials"),
    ("gamma: 1.5\n", "gamma"),
    ("gamma: .nan\n", "gamma"),
    ("seed: -1\n", "seed"),
    ("seed: 99999999999999999999999\n", "seed"),
    ("checkpoint_every: 0\n", "checkpoint_every"),
    ("paper_end_time: -3\n", "paper_end_time"),
    ("name: ../../x\n", "name"),
    ("name: /etc/x\n", "name"),
    ("name: ''\n", "name"),
    ("name: .hidden\n", "name"),
    ("name: " + "x" * 200 + "\n", "name"),
    ("name: [a]\n", "name"),
    ("cacla: {sigma_start: .inf}\n", "cacla.sigma_start"),
    ("cacla: {sigma_start: -0.1}\n", "sigma_start"),
    ("cacla: {actor_init: .inf}\n", "cacla.actor_init"),
    ("cacla: {actor_target: nowhere}\n", "cacla.actor_target"),
    ("cacla: 3\n", "cacla"),
    ("sarsa: {values: []}\n", "values"),
    ("sarsa: {values: [0.5, -1]}\n", "values"),
    ("sarsa: {values: [.inf]}\n", "sarsa.values"),
    ("sarsa: {tie_break: coin}\n", "sarsa.tie_break"),
    ("sarsa: {alpha: 0}\n", "alpha"),
    ("rbf: {width_scale: .inf}\n", "rbf.width_scale"),
    ("rbf: {width_scale: 0}\n", "width_scale"),
    ("rbf: {centers: [34]}\n", "rbf.centers"),
    ("rbf: {centers: [0, 3]}\n", "centers"),
    ("rbf: {centers: [100000, 100000]}\n", "weights"),
    ("rbf: {normalize: maybe}\n", "rbf.normalize"),
    ("integrator: {method: euler}\n", "integrator.method"),
    ("integrator: {method: dopri5, rtol: 1.0e+300}\n", "rtol"),
    ("integrator: {method: dopri5, rtol: 1.0e-300}\n", "rtol"),
    ("integrator: {method: dopri5, atol: .inf}\n", "integrator.atol"),
    ("integrator: {substeps: 100000000}\n", "substeps"),
    ("integrator: {substeps: 7}\n", "substeps"),
    ("integrator: {chunk: 0}\n", "chunk"),
    ("integrator: {nativ: true}\n", "integrator.nativ"),
    ("a: " + "[" * 5000 + "\n", "nested"),
    ("[1, 2, 3]\n", "mapping at the top level"),
    ("just text\n", "mapping at the top level"),
    ("", "mapping at the top level"),
    ("name: x\n  bad indent: 1\n", "not valid YAML"),
    ("{1: 2}\n", "unknown key"),
    ("? [1, 2]\n: 3\n", "key"),
    ("name: !!python/object:os.system x\n", "not valid YAML"),
    # system parameters are typed by the parameter dataclass: a flag is true/false, an integer an integer
    ('system_params: {taper: "no"}\n', "taper must be true or false, got 'no'"),
    ("system_params: {taper: 1}\n", "taper must be true or false"),
    ("system_params: {mass: true}\n", "mass must be a number"),
    ('system_params: {mass: "2"}\n', "mass must be a number"),
    ("system_params: {max_steps: 1600.0}\n", "max_steps must be an integer"),
    # huge-but-finite constants that overflowed (OverflowError, ZeroDivisionError) or asked for terabytes
    ("system_params: {goal_radius: 1.0e+308}\n", "goal_radius must be a finite number > 0 within"),
    ("system_params: {length: 1.0e+200}\n", "system_params: length"),
    ("system_params: {max_steps: 1000000000000}\n", "max_steps must be an integer within"),
    ("system_params: {decision_interval: 1.0e+155}\n", "decision_interval"),
    ("system: double_integrator\nsystem_params: {q_position: 1.0e+100}\n", "system_params: q_position"),
    ("system: double_integrator\nsystem_params: {goal_radius: 1.0e+200}\n", "system_params: goal_radius"),
    ("system: cart_pole\nsystem_params: {gravity: 1.0e+308}\n", "system_params: gravity"),
    ("system: cart_pole\nsystem_params: {pole_mass: 1.0e-300}\n", "system_params: pole_mass"),
]


@pytest.mark.parametrize("text,needle", BAD_CONFIGS, ids=[f"cfg{i}" for i in range(len(BAD_CONFIGS))])
def test_bad_config_is_one_line_exit_2_naming_the_file(tmp_path, capsys, text, needle):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    out = tmp_path / "out"
    assert main(["train", str(path), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("safe-rl: error: "), err
    assert str(path) in err and needle in err, err
    assert len(err) < 400, err  # cut to a sane length, never the whole value
    assert not out.exists()  # nothing written


def test_binary_and_huge_files_are_refused(tmp_path, capsys):
    binary = tmp_path / "bin.yaml"
    binary.write_bytes(b"name: \xff\xfe\x00\x01\n")
    huge = tmp_path / "huge.yaml"
    huge.write_text("name: " + "x" * 2_000_000 + "\n")
    for path, needle in ((binary, "not UTF-8"), (huge, "larger than")):
        assert main(["train", str(path), "--out", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err
        assert needle in err and str(path) in err and err.count("\n") == 1


def test_a_run_is_never_replaced_without_overwrite(tmp_path, capsys):
    cfg = tmp_path / "exp.yaml"
    cfg.write_text("name: keep\nalgorithm: sarsa\nruns: 1\ntrials: 2\nintegrator: {method: rk4, native: true}\n")
    out = tmp_path / "runs"
    assert main(["train", str(cfg), "--out", str(out), "--no-progress"]) == 0
    records = out / "keep" / "records.npz"
    before = records.read_bytes()
    capsys.readouterr()
    assert main(["train", str(cfg), "--out", str(out), "--no-progress"]) == 2
    assert "--resume continues it, --overwrite replaces it" in capsys.readouterr().err
    assert records.read_bytes() == before
    assert main(["train", str(cfg), "--out", str(out), "--no-progress", "--resume", "--overwrite"]) == 2
    assert main(["train", str(cfg), "--out", str(out), "--no-progress", "--overwrite"]) == 0


def test_out_problems_are_one_line_errors(tmp_path, capsys):
    cfg = tmp_path / "exp.yaml"
    cfg.write_text("name: x\nalgorithm: sarsa\nruns: 1\ntrials: 2\n")
    a_file = tmp_path / "file"
    a_file.write_text("")
    for out, needle in ((str(a_file), "is a file"), ("", "--out must name a folder"),
                        (str(a_file / "below"), "--out")):
        assert main(["train", str(cfg), "--out", out, "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert needle in err and err.count("\n") == 1, err


@pytest.mark.parametrize("flag", [["--directions", "0"], ["--directions", "1000000000"], ["--intervals", "99999"],
                                  ["--family-values", "100000"], ["--grid", "100000"]])
def test_bound_sizes_are_bounded(capsys, flag):
    """Every size option of `safe-rl bound` has a ceiling: no request for hours of work or GBs."""
    assert main(["bound", "--system", "pendulum", "--quiet", *flag]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and flag[0] in err


def test_evaluate_refuses_tolerances_that_cannot_be_trusted(capsys):
    for flag in (["--rtol", "1e300"], ["--rtol", "1e-300"], ["--substeps", "0"]):
        assert main(["evaluate", "--system", "pendulum", "--w", "0.2", "--integrator", "dopri5", *flag]) == 2
        assert capsys.readouterr().err.count("\n") == 1


def _records_variants(tmp_path):
    """(name, writer) pairs of malformed records files."""
    import zipfile

    import numpy as np

    good = {"end_time": np.ones((2, 3)), "ret": np.ones((2, 3)), "mean_w": np.ones((2, 3)),
            "steps": np.ones((2, 3), np.int64), "violations": np.zeros((2, 3), np.int64),
            "corrections": np.zeros((2, 3), np.int64), "truncated": np.zeros((2, 3), bool),
            "last_trial_w": np.ones((2, 5))}

    def npz(**changes):
        data = {**good, **changes}
        return lambda p: np.savez(p, **{k: v for k, v in data.items() if v is not None})

    def bomb(p):  # a small file that unpacks to 2 GB of zeros
        with zipfile.ZipFile(p, "w", zipfile.ZIP_DEFLATED) as z:
            with z.open("end_time.npy", "w", force_zip64=True) as fh:
                chunk = bytes(1 << 24)
                for _ in range(128):
                    fh.write(chunk)

    return [
        ("empty", lambda p: p.write_bytes(b"")),
        ("text", lambda p: p.write_text("not a zip")),
        ("truncated", lambda p: (npz()(p), p.write_bytes(p.read_bytes()[:200]))),
        ("npy", lambda p: np.save(p.with_suffix(".npy"), np.ones(3)) or p.write_bytes(
            p.with_suffix(".npy").read_bytes())),
        ("missing field", npz(ret=None)),
        ("1-D", npz(end_time=np.ones(3))),
        ("zero trials", npz(end_time=np.ones((2, 0)))),
        ("zero runs", npz(end_time=np.ones((0, 3)))),
        ("strings", npz(end_time=np.array([["a", "b", "c"]] * 2))),
        ("int end_time", npz(end_time=np.ones((2, 3), np.int64))),
        ("shape mismatch", npz(steps=np.ones((2, 4), np.int64))),
        ("float steps", npz(steps=np.ones((2, 3)))),
        ("bad last_trial_w", npz(last_trial_w=np.ones((3, 5)))),
        ("zip bomb", bomb),
    ]


@pytest.mark.slow
def test_bad_records_are_one_line_errors(tmp_path, capsys):
    cases = _records_variants(tmp_path)
    for i, (name, write) in enumerate(cases):
        path = tmp_path / f"r{i}.npz"
        write(path)
        png = tmp_path / f"r{i}.png"
        assert main(["plot", str(path), "--out", str(png)]) == 2, name
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and str(path) in err and "not a records file" in err, (name, err)
        assert not png.exists(), name


def test_train_overrides_are_strict_and_recorded(tmp_path, capsys):
    import json

    cfg = tmp_path / "exp.yaml"
    cfg.write_text("name: ov\nalgorithm: sarsa\nruns: 1\ntrials: 2\nintegrator: {method: rk4, native: true}\n")
    out = tmp_path / "runs"
    assert main(["train", str(cfg), "--out", str(out), "--no-progress", "--runs", "2", "--trials", "3",
                 "--seed", "7", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    saved = json.loads((out / "ov" / "config.json").read_text())
    assert summary["runs"] == 2 and (saved["runs"], saved["trials"], saved["seed"]) == (2, 3, 7)
    for flag, value in (("--runs", "0"), ("--trials", "1"), ("--seed", "-3")):
        assert main(["train", str(cfg), "--out", str(tmp_path / "o2"), flag, value]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and flag in err, err


def test_train_logger_csv_writes_every_trial(tmp_path, capsys):
    cfg = tmp_path / "exp.yaml"
    cfg.write_text("name: lg\nalgorithm: sarsa\nruns: 2\ntrials: 3\nintegrator: {method: rk4, native: true}\n")
    out = tmp_path / "runs"
    assert main(["train", str(cfg), "--out", str(out), "--no-progress", "--logger", "csv"]) == 0
    files = {f"{p.parent.name}/{p.name}": p for p in (out / "lg" / "logs").rglob("*.csv")}
    assert {"run0/end_time.csv", "run1/violations.csv"} <= set(files)
    rows = [line.split(",") for line in files["run0/end_time.csv"].read_text().splitlines()]
    assert [int(r[0]) for r in rows] == [1, 2, 3] and all(float(r[1]) > 0 for r in rows)


# ---- files that are not regular files, outputs that cannot be written, values the CLI refuses ----------------
@contextlib.contextmanager
def _at_most(seconds: int):
    """Fail instead of hanging (a FIFO read blocks until someone writes)."""
    def expire(*_):
        raise AssertionError(f"still blocked after {seconds} s")

    old = signal.signal(signal.SIGALRM, expire)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


@pytest.fixture
def special_files(tmp_path):
    """(path, the kind the error must name) for each kind of file that is not a regular one."""
    fifo = tmp_path / "fifo.yaml"
    os.mkfifo(fifo)
    folder = tmp_path / "folder.yaml"
    folder.mkdir()
    short = Path(tempfile.mkdtemp(prefix="sr", dir="/tmp"))  # a socket path must stay below 108 bytes
    sock = socket.socket(socket.AF_UNIX)
    sock.bind(str(short / "s.yaml"))
    link = tmp_path / "link.yaml"  # a link is judged by what it points to
    link.symlink_to("/dev/zero")
    yield [(Path("/dev/zero"), "a character device"), (Path("/dev/urandom"), "a character device"),
           (link, "a character device"), (fifo, "a FIFO"), (folder, "a directory"), (short / "s.yaml", "a socket")]
    sock.close()
    shutil.rmtree(short)


def _one_line_naming(err: str, *words: str) -> None:
    assert err.count("\n") == 1 and err.startswith("safe-rl: error: ") and "Traceback" not in err, err
    assert all(w in err for w in words), (words, err)


@pytest.mark.parametrize("command", ["train", "sweep", "reproduce", "plot", "bound"])
def test_special_files_are_refused_before_reading(tmp_path, capsys, special_files, command):
    """/dev/zero (a MemoryError before), a FIFO (a hang before), a directory, a socket: refused by kind."""
    out = tmp_path / "out"
    for path, kind in special_files:
        argv = {"train": ["train", str(path), "--out", str(out), "--no-progress"],
                "sweep": ["sweep", str(path), "--out", str(out), "--no-progress"],
                "reproduce": ["reproduce", "--config", str(path), "--out", str(out), "--no-progress"],
                "plot": ["plot", str(path), "--out", str(tmp_path / "curve.png")],
                "bound": ["bound", "--system", "pendulum", "--quiet", "--records", str(path)]}[command]
        with _at_most(20):
            assert main(argv) == 2, path
        _one_line_naming(capsys.readouterr().err, str(path), f"{kind}, not a regular file")
        assert not out.exists() and not (tmp_path / "curve.png").exists()


def test_a_fifo_swapped_in_after_the_check_cannot_block(tmp_path, monkeypatch):
    """The check is repeated on the opened descriptor (opened without blocking)."""
    from safe_rl import files
    from safe_rl.training import config

    regular = tmp_path / "regular.yaml"
    regular.write_text("runs: 2\n")
    fifo = tmp_path / "fifo.yaml"
    os.mkfifo(fifo)
    real_stat = os.stat
    monkeypatch.setattr(files.os, "stat", lambda p, *a, **k: real_stat(regular if str(p) == str(fifo) else p))
    with _at_most(20), pytest.raises(config.ConfigError, match="a FIFO, not a regular file"):
        config.load_experiment(fifo)


def test_a_sweep_base_or_suite_member_that_is_a_fifo_is_refused(tmp_path, capsys):
    fifo = tmp_path / "base.yaml"
    os.mkfifo(fifo)
    sweep = tmp_path / "sweep.yaml"
    sweep.write_text("base: base.yaml\n")
    suite = tmp_path / "suite.yaml"
    suite.write_text("experiments: [base.yaml]\n")
    for argv in (["sweep", str(sweep), "--out", str(tmp_path / "o")],
                 ["reproduce", "--config", str(suite), "--out", str(tmp_path / "o")]):
        with _at_most(20):
            assert main(argv) == 2
        err = capsys.readouterr().err
        _one_line_naming(err, str(fifo), "a FIFO, not a regular file")
        assert not (tmp_path / "o").exists()


def test_bound_refuses_a_records_zip_bomb(tmp_path, capsys, monkeypatch):
    """`bound --records` reads only end_time, but checks what the archive unpacks to first (the
    limit lowered here, so that a real records file stands in for a small file of gigabytes)."""
    import numpy as np

    from safe_rl.training import records

    path = tmp_path / "bomb.npz"
    np.savez_compressed(path, end_time=np.zeros((20, 1000)))
    assert path.stat().st_size < 10_000
    monkeypatch.setattr(records, "MAX_RECORDS_BYTES", 100_000)
    assert main(["bound", "--system", "pendulum", "--quiet", "--records", str(path)]) == 2
    _one_line_naming(capsys.readouterr().err, str(path), "unpacks to 160,")


def test_output_files_are_checked_before_any_work(tmp_path, capsys, monkeypatch):
    """evaluate --plot and plot --out: a missing folder, a directory, a FIFO, an existing file."""
    import safe_rl.evaluation

    def no_rollout(*_, **__):
        raise AssertionError("the rollout ran before the output was checked")

    monkeypatch.setattr(safe_rl.evaluation, "rollout_constant", no_rollout)
    records = tmp_path / "run" / "records.npz"
    records.parent.mkdir()
    from safe_rl.training.records import TrialRecords

    TrialRecords.empty(2, 3, 10, "cpu").save_npz(records)
    folder = tmp_path / "folder.png"
    folder.mkdir()
    (folder / "inside").write_text("kept")
    fifo = tmp_path / "fifo.png"
    os.mkfifo(fifo)
    existing = tmp_path / "existing.png"
    existing.write_bytes(b"kept")
    cases = [(tmp_path / "missing" / "x.png", [], "no folder"), (folder, [], "is a directory"),
             (folder, ["--overwrite"], "is a directory"), (fifo, ["--overwrite"], "is a FIFO"),
             (existing, [], "exists; --overwrite replaces it"), (Path(" "), [], "must name a file")]
    for target, extra, needle in cases:
        for argv in (["evaluate", "--w", "0.2", "--plot", str(target), *extra],
                     ["plot", str(records), "--out", str(target), *extra]):
            with _at_most(20):
                assert main(argv) == 2, argv
            _one_line_naming(capsys.readouterr().err, "--plot" if argv[0] == "evaluate" else "--out", needle)
    assert existing.read_bytes() == b"kept" and (folder / "inside").read_text() == "kept"
    assert not (tmp_path / "missing").exists()


@pytest.mark.parametrize("value", ["nan", "inf", "-inf", "1e309", "-1e309"])
def test_evaluate_refuses_a_non_finite_w_and_says_what_the_env_would_do(capsys, value):
    assert main(["evaluate", "--system", "pendulum", f"--w={value}"]) == 2
    _one_line_naming(capsys.readouterr().err, "--w must be a finite number", "NaN to the system's fallback",
                     "-inf and +inf to the ends of its range")


def test_the_library_still_maps_a_non_finite_w():
    """The refusal is the command line's: the env maps NaN to the fallback and ±inf to the range ends."""
    from safe_rl.evaluation import rollout_constant
    from safe_rl.systems import Pendulum

    p = Pendulum()
    for w, applied in ((math.nan, p.param_fallback), (math.inf, p.param_high), (-math.inf, p.param_low)):
        s = rollout_constant("pendulum", w, max_steps=2)
        assert s.applied_w == pytest.approx(applied) and s.corrections == 2 and s.violations == 0


@pytest.mark.parametrize("argv", [["reproduce", "--quick", "--no-progress"], ["sweep", "configs/sweeps/smoke.yaml"]])
@pytest.mark.parametrize("workers", ["0", "-1"])
def test_workers_below_one_are_refused(tmp_path, capsys, argv, workers):
    """`--workers 0` used to start Ray on every core."""
    out = tmp_path / "out"
    assert main([*argv, "--out", str(out), "--workers", workers]) == 2
    _one_line_naming(capsys.readouterr().err, "--workers must be an integer >= 1", workers)
    assert not out.exists()


def test_the_library_refuses_workers_below_one(tmp_path):
    from safe_rl.reproduction import reproduce
    from safe_rl.execution.ray_session import connect

    for bad in (0, -2, True, 1.5):
        with pytest.raises(ValueError, match="--workers must be an integer >= 1"):
            reproduce("configs/table1.yaml", tmp_path / "o", quick=True, workers=bad, progress=False)
        with pytest.raises(ValueError, match="--workers must be an integer >= 1"):
            connect(None, bad)
    assert not (tmp_path / "o").exists()


# ---- every system constant: typed strictly, and finite ranges that cannot overflow ----------------------------
def _param_fields():
    import dataclasses
    import typing

    from safe_rl.systems import CartPoleParams, DoubleIntegratorParams, PendulumParams

    for name, cls in (("pendulum", PendulumParams), ("double_integrator", DoubleIntegratorParams),
                      ("cart_pole", CartPoleParams)):
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            yield name, f.name, hints[f.name]


PARAM_FIELDS = list(_param_fields())


@pytest.mark.parametrize("system,field,kind", PARAM_FIELDS, ids=[f"{s}.{f}" for s, f, _ in PARAM_FIELDS])
def test_every_system_constant_is_typed_and_bounded(system, field, kind):
    """Each constant of each built-in system: a wrong type, a huge or a tiny finite value is one
    ``ValueError`` naming it, never an ``OverflowError``, a ``ZeroDivisionError`` or a flag read as a number."""
    from safe_rl.systems import make_system
    from safe_rl.systems.params import MAX_MAGNITUDE, MAX_STEPS

    wrong_types = {bool: ["no", 1, 0.0, None], int: [3.0, True, "3", None], float: [True, "2", None, [1.0]]}[kind]
    out_of_range = {bool: [], int: [0, -1, MAX_STEPS + 1, 10**30],
                    float: [1e308, -1e308, 10 * MAX_MAGNITUDE, 1e-300, 5e-324, -1e-300]}[kind]
    for value in wrong_types + out_of_range:
        with pytest.raises(ValueError, match=rf"^{field} must be"):
            make_system(system, **{field: value})


def test_numpy_scalars_and_integers_are_numbers():
    import numpy as np

    from safe_rl.systems import Pendulum

    p = Pendulum(mass=np.float64(1.3), length=1, max_steps=np.int64(100), taper=np.bool_(False)).params
    assert (p.mass, p.length, p.max_steps, p.taper) == (1.3, 1.0, 100, False)
    assert type(p.length) is float and type(p.max_steps) is int and type(p.taper) is bool


def test_the_range_ends_build_or_refuse_in_one_line():
    """At the ends of every real constant's range the constructor either builds a system or
    refuses it with a ``ValueError`` (the cart-pole's, whose proof runs per constant set, in the slow test)."""
    _range_ends(("pendulum", "double_integrator"))


@pytest.mark.slow
def test_the_cart_pole_range_ends_build_or_refuse_in_one_line():
    _range_ends(("cart_pole",))


def _range_ends(systems):
    from safe_rl.systems import make_system
    from safe_rl.systems.params import MAX_MAGNITUDE, MIN_MAGNITUDE

    built = 0
    for system, field, kind in PARAM_FIELDS:
        if system not in systems or kind is not float:
            continue
        for value in (MAX_MAGNITUDE, MIN_MAGNITUDE, -MAX_MAGNITUDE):
            try:
                sys_ = make_system(system, **{field: value})
            except ValueError as err:
                assert "\n" not in str(err)
                continue
            built += 1
            x = sys_.start_state(1)
            assert bool(torch.isfinite(sys_.lyapunov(x)).all()) and bool(torch.isfinite(sys_.closed_loop(
                x, torch.full((1, 1), sys_.param_high, dtype=torch.float64))).all()), (system, field, value)
    assert built > 0


# ---- a long TMPDIR -----------------------------------------------------------------------------------------------
@pytest.mark.long  # (tens of seconds: the long checks, which CI runs too)
def test_local_ray_starts_under_a_long_tmpdir(tmp_path):
    """Ray's Unix sockets may not have paths over 107 bytes; a long $TMPDIR made `ray.init` fail
    with a traceback. The sweep runs, its Ray session in a short folder (said in one warning)."""
    long_tmp = tmp_path / ("t" * 90)
    long_tmp.mkdir()
    base = tmp_path / "base.yaml"
    base.write_text("name: lt\nalgorithm: sarsa\nruns: 1\ntrials: 2\nintegrator: {method: rk4, native: true}\n")
    sweep = tmp_path / "sweep.yaml"
    sweep.write_text("base: base.yaml\n")
    env = {k: v for k, v in os.environ.items() if k != "RAY_TMPDIR"}
    env.update(TMPDIR=str(long_tmp), OMP_NUM_THREADS="1")
    run = subprocess.run([sys.executable, "-m", "safe_rl.cli", "sweep", str(sweep), "--out", str(tmp_path / "o"),
                          "--workers", "1", "--no-progress", "--json"], capture_output=True, text=True, env=env,
                         timeout=300)
    assert run.returncode == 0 and "Traceback" not in run.stderr, run.stderr[-2000:]
    assert "$TMPDIR is too long for the socket paths of local Ray" in run.stderr
    assert len(json.loads(run.stdout)) == 1


def test_a_short_tmpdir_leaves_ray_alone(monkeypatch):
    from safe_rl.execution import ray_session

    monkeypatch.delenv("RAY_TMPDIR", raising=False)
    monkeypatch.setenv("TMPDIR", "/tmp")
    assert ray_session._short_ray_temp_dir() is None
    monkeypatch.setenv("RAY_TMPDIR", "/tmp/" + "r" * 80)  # Ray's own variable comes first
    folder = ray_session._short_ray_temp_dir()
    assert folder is not None and len(os.path.join(folder, ray_session._RAY_SOCKET_TAIL)) <= ray_session.AF_UNIX_PATH_MAX
    info = os.lstat(folder)
    assert stat.S_ISDIR(info.st_mode) and info.st_uid == os.getuid()
    assert ray_session._short_ray_temp_dir() == folder  # the same folder next time, not one more


def test_a_sweep_manifest_that_is_a_fifo_or_a_device_is_refused_on_resume(tmp_path, capsys):
    import os

    (tmp_path / "base.yaml").write_text("name: b\nruns: 1\ntrials: 2\n")
    sweep = tmp_path / "sweep.yaml"
    sweep.write_text("base: base.yaml\nvary: {gamma: [0.5]}\n")
    for kind in ("fifo", "device"):
        out = tmp_path / f"out_{kind}"
        out.mkdir()
        manifest = out / "sweep.json"
        if kind == "fifo":
            os.mkfifo(manifest)
        else:
            manifest.symlink_to("/dev/zero")
        assert main(["sweep", str(sweep), "--out", str(out), "--resume", "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "sweep.json" in err, err
