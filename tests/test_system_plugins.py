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
