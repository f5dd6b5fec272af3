"""Systems defined outside the package reach every entry point: 'module:Class' and entry points."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from safe_rl.cli import main
from safe_rl.systems.registry import SYSTEMS, resolve_system

# a module outside the package that defines a system (the one of test_custom_system.py) and a non-system
PLUGIN = "from test_custom_system import Cart1D  # noqa: F401\n\nNOT_A_SYSTEM = 3\n"


@pytest.fixture
def plugin(tmp_path, monkeypatch):
    (tmp_path / "my_plugin_systems.py").write_text(PLUGIN)
    monkeypatch.syspath_prepend(str(Path(__file__).parent))
    monkeypatch.syspath_prepend(str(tmp_path))
    yield "my_plugin_systems:Cart1D"
    for name in [n for n in SYSTEMS if n.startswith("my_plugin") or n == "cart1d_ep"]:
        SYSTEMS.pop(name)


@pytest.mark.long  # (train, evaluate and bound of a plug-in: the long checks, which CI runs)
def test_module_class_name_trains_evaluates_and_bounds(plugin, tmp_path, capsys):
    cfg = tmp_path / "exp.yaml"
    cfg.write_text(f"name: plug\nalgorithm: cacla\nsystem: '{plugin}'\nruns: 2\ntrials: 3\ngamma: 0.9\n"
                   "rbf: {centers: [9]}\nintegrator: {method: rk4, substeps: 8, chunk: 8, compile: false}\n")
    assert main(["train", str(cfg), "--out", str(tmp_path / "runs"), "--no-progress", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["violations"] == 0 and summary["runs"] == 2
    assert main(["evaluate", "--system", plugin, "--w", "2.0", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["end_time"] > 0
    assert main(["bound", "--system", plugin, "--grid", "3", "--directions", "4", "--family-values", "2",
                 "--quiet", "--json"]) == 0
    rows = {r["key"]: r for r in json.loads(capsys.readouterr().out)["rows"]}
    assert rows["safe_family"]["end_time"] <= rows["best_constant"]["end_time"]
    sweep = tmp_path / "sweep.yaml"  # on Ray: the workers import the plug-in from the driver's path
    sweep.write_text("base: exp.yaml\nvary: {gamma: [0.5]}\n")
    assert main(["sweep", str(sweep), "--out", str(tmp_path / "sweep"), "--no-progress", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["values"]["gamma"] for r in rows] == [0.9, 0.5] and all(r["violations"] == 0 for r in rows)


def test_entry_point_systems_are_found(plugin, tmp_path, monkeypatch):
    dist = tmp_path / "my_plugin_dist-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: my-plugin-dist\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text(f"[safe_rl.systems]\ncart1d_ep = {plugin}\n")
    factory = resolve_system("cart1d_ep")
    assert factory.__name__ == "Cart1D" and "cart1d_ep" in SYSTEMS


@pytest.mark.parametrize("name,needle", [
    ("nowhere_module_xyz:Thing", "cannot import module"),
    ("my_plugin_systems:Missing", "has no 'Missing'"),
    ("my_plugin_systems:NOT_A_SYSTEM", "not a ControlAffineSystem"),
    ("not_registered_anywhere", "unknown system"),
])
def test_bad_system_names_are_one_line_errors(plugin, name, needle, capsys):
    assert main(["evaluate", "--system", name, "--w", "1.0"]) == 2
    err = capsys.readouterr().err
    assert needle in err and err.count("\n") == 1


# ---- an import path names a system class and nothing else ---------------------------------------
#: a module whose every name but ``Cart1D`` would do something if called; each writes the witness
HOSTILE = '''
import pathlib
from test_custom_system import Cart1D  # noqa: F401

WITNESS = pathlib.Path(__file__).with_name("witness")


def make_system(**kwargs):
    WITNESS.write_text("a function was called")


class NotASystem:
    def __init__(self, **kwargs):
        WITNESS.write_text("a class that is not a system was built")


class _Calls:
    def __call__(self, **kwargs):
        WITNESS.write_text("an instance was called")


instance = _Calls()
'''

#: (import path, system_params, a word the one-line refusal must contain)
HOSTILE_TARGETS = [
    ("os:system", {"command": "touch {witness}"}, "builtin_function_or_method"),
    ("subprocess:getoutput", {"cmd": "touch {witness}"}, "function"),
    ("shutil:rmtree", {"path": "{victim}"}, "function"),
    ("builtins:eval", {"source": "open('{witness}', 'w')"}, "builtin_function_or_method"),
    ("hostile_systems:make_system", {}, "function"),
    ("hostile_systems:NotASystem", {}, "the class NotASystem"),
    ("hostile_systems:instance", {}, "_Calls"),
    ("safe_rl.systems.base:ControlAffineSystem", {}, "abstract"),
    ("os.path:join()", {}, "not of the form"),
]


@pytest.fixture
def hostile(tmp_path, monkeypatch):
    (tmp_path / "hostile_systems.py").write_text(HOSTILE)
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "keep.txt").write_text("still here")
    monkeypatch.syspath_prepend(str(Path(__file__).parent))
    monkeypatch.syspath_prepend(str(tmp_path))
    yield tmp_path / "witness", victim
    for name in [n for n in SYSTEMS if ":" in n]:
        SYSTEMS.pop(name)


def _params(params: dict, witness: Path, victim: Path) -> dict:
    return {k: v.format(witness=witness, victim=victim) for k, v in params.items()}


@pytest.mark.parametrize("target,params,needle", HOSTILE_TARGETS, ids=[t for t, _, _ in HOSTILE_TARGETS])
def test_a_config_naming_a_non_system_runs_nothing(hostile, tmp_path, capsys, target, params, needle):
    witness, victim = hostile
    cfg = tmp_path / "exp.yaml"
    cfg.write_text(json.dumps({"name": "x", "system": target, "system_params": _params(params, witness, victim),
                               "runs": 1, "trials": 2}))
    assert main(["train", str(cfg), "--out", str(tmp_path / "runs"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(cfg) in err and "system" in err and needle in err, err
    assert not witness.exists() and (victim / "keep.txt").is_file()
    assert not (tmp_path / "runs").exists()  # refused before anything was written


@pytest.mark.parametrize("target,params,needle", HOSTILE_TARGETS[:3] + HOSTILE_TARGETS[5:7],
                         ids=[t for t, _, _ in HOSTILE_TARGETS[:3] + HOSTILE_TARGETS[5:7]])
def test_every_command_and_sweep_override_refuses_a_non_system(hostile, tmp_path, capsys, target, params, needle):
    witness, victim = hostile
    for argv in (["evaluate", "--system", target, "--w", "1.0"],
                 ["bound", "--system", target, "--grid", "3", "--directions", "4", "--family-values", "2", "--quiet"]):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and needle in err, err
    base = tmp_path / "base.yaml"
    base.write_text("name: b\nruns: 1\ntrials: 2\n")
    sweep = tmp_path / "sweep.yaml"
    sweep.write_text(json.dumps({"base": "base.yaml", "overrides": {"system": target,
                                                                    **{f"system_params.{k}": v for k, v in
                                                                       _params(params, witness, victim).items()}},
                                 "vary": {"gamma": [0.5]}}))
    assert main(["sweep", str(sweep), "--out", str(tmp_path / "s"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and needle in err, err
    assert not witness.exists() and (victim / "keep.txt").is_file()


def test_an_entry_point_naming_a_non_system_is_refused(hostile, tmp_path, monkeypatch):
    witness, _ = hostile
    dist = tmp_path / "hostile_dist-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: hostile-dist\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[safe_rl.systems]\nsneaky = hostile_systems:make_system\n")
    with pytest.raises(ValueError, match="not a ControlAffineSystem subclass"):
        resolve_system("sneaky")
    assert "sneaky" not in SYSTEMS and not witness.exists()
