"""A config's ``system: "module:Class"`` is found beside the config, then in the current folder, without PYTHONPATH."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import pytest

from safe_rl.cli import main
from safe_rl.systems.registry import SYSTEMS, resolve_system
from safe_rl.training import load_experiment

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ("name: mine\nalgorithm: cacla\nsystem: '{system}'\nruns: 2\ntrials: 2\ngamma: 0.9\ncheckpoint_every: 1\n"
          "rbf: {{centers: [5, 5]}}\ncacla: {{sigma_start: 1.0, actor_init: 1.0}}\n"
          "integrator: {{method: rk4, substeps: 5, chunk: 5, compile: false}}\n")


@pytest.fixture
def beside(tmp_path, monkeypatch):
    """``cfg/my_system.py`` (examples/custom_system.py) and ``cfg/exp.yaml`` naming it; the test runs in
    ``elsewhere/``, and nothing it imports, registers or puts on ``sys.path`` outlives it."""
    folder, elsewhere = tmp_path / "cfg", tmp_path / "elsewhere"
    folder.mkdir()
    elsewhere.mkdir()
    shutil.copy(ROOT / "examples" / "custom_system.py", folder / "my_system.py")
    (folder / "exp.yaml").write_text(CONFIG.format(system="my_system:SpringMass"))
    monkeypatch.chdir(elsewhere)
    monkeypatch.delenv("PYTHONPATH", raising=False)
    monkeypatch.setattr(sys, "path", list(sys.path))  # restored afterwards
    before = set(SYSTEMS)
    yield folder
    for name in set(SYSTEMS) - before:
        SYSTEMS.pop(name)
    for name in [m for m in sys.modules if m.split(".")[0] in ("my_system", "my_pkg", "shadowed")]:
        sys.modules.pop(name)


def test_a_config_trains_its_system_from_beside_it_in_another_folder(beside, tmp_path, capsys):
    with pytest.raises(ImportError):
        __import__("my_system")  # not importable from here on its own
    out = tmp_path / "elsewhere" / "runs"
    assert main(["train", str(beside / "exp.yaml"), "--out", str(out), "--no-progress", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["runs"] == 2 and summary["violations"] == 0
    assert sys.modules["my_system"].__file__ == str(beside.resolve() / "my_system.py")
    assert str(beside.resolve()) == sys.path[-1]  # for Ray workers and unpickling, at the end of the path


def test_the_config_folder_comes_before_the_current_folder(beside, tmp_path):
    here = tmp_path / "elsewhere"
    (here / "my_system.py").write_text("raise RuntimeError('the current folder was searched first')\n")
    cfg = load_experiment(beside / "exp.yaml")
    assert cfg.system == "my_system:SpringMass" and SYSTEMS[cfg.system].__name__ == "SpringMass"


def test_the_current_folder_serves_the_command_line_and_packages(beside, tmp_path, capsys):
    here = tmp_path / "elsewhere"
    shutil.copy(beside / "my_system.py", here / "shadowed.py")
    assert main(["evaluate", "--system", "shadowed:SpringMass", "--w", "2.0", "--integrator", "rk4",
                 "--substeps", "5", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["end_time"] > 0
    pkg = beside / "my_pkg"  # a dotted path: a package beside the config
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    shutil.copy(beside / "my_system.py", pkg / "plant.py")
    (beside / "pkg.yaml").write_text(CONFIG.format(system="my_pkg.plant:SpringMass"))
    assert load_experiment(beside / "pkg.yaml").system == "my_pkg.plant:SpringMass"


def test_a_subfolder_of_that_name_is_not_a_module(beside, tmp_path):
    (tmp_path / "elsewhere" / "nowhere_xyz").mkdir()  # a namespace portion, not a module
    with pytest.raises(ValueError, match="cannot import module 'nowhere_xyz'.*looked in"):
        resolve_system("nowhere_xyz:Thing")


def test_the_search_keeps_the_import_path_rules(beside, tmp_path):
    (beside / "hostile.py").write_text("import os\nsystem = os.system\nclass NotASystem:\n    pass\n")
    for target, needle in [("hostile:system", "not a ControlAffineSystem subclass"),
                           ("hostile:NotASystem", "the class NotASystem"),
                           ("../hostile:NotASystem", "is not of the form"),
                           ("hostile:NotASystem()", "is not of the form")]:
        (beside / "bad.yaml").write_text(CONFIG.format(system=target))
        with pytest.raises(ValueError, match=needle.replace("(", r"\(")):
            load_experiment(beside / "bad.yaml")


@pytest.mark.long  # (tens of seconds: the long checks, which CI runs too)
def test_a_sweep_trains_it_on_ray_workers(beside, tmp_path, capsys):
    (beside / "sweep.yaml").write_text("base: exp.yaml\nvary: {gamma: [0.5]}\n")
    out = tmp_path / "elsewhere" / "sweep"
    assert main(["sweep", str(beside / "sweep.yaml"), "--out", str(out), "--no-progress", "--json",
                 "--workers", "1"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["values"]["gamma"] for r in rows] == [0.9, 0.5] and all(r["violations"] == 0 for r in rows)
