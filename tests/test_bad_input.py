"""Malformed configs and command lines: one line on stderr naming the file, exit 2, nothing written."""

from __future__ import annotations

import pytest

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
