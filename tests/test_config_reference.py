"""The config reference (docs/config.md) is generated from the config classes and covers every key."""

from __future__ import annotations

import dataclasses
import runpy
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from safe_rl.systems.base import ControlAffineSystem
from safe_rl.training.config import ExperimentConfig, SuiteConfig
from safe_rl.training.config_reference import (EXPERIMENT_SECTIONS, SYSTEM_ATTRIBUTES, all_entries, config_entries,
                                               config_reference, field_docs, reference_problems)

ROOT = Path(__file__).resolve().parent.parent
PAGE = ROOT / "docs" / "config.md"


def test_the_committed_page_is_what_the_generator_writes_now():
    assert PAGE.read_text() == config_reference(), \
        "docs/config.md is out of date: run .venv/bin/python scripts/config_reference.py"


def test_the_script_checks_and_writes_the_page(tmp_path, capsys):
    script = runpy.run_path(str(ROOT / "scripts" / "config_reference.py"))  # its main(), not run
    out = tmp_path / "config.md"
    assert script["main"](["--out", str(out), "--check"]) == 1  # no page yet
    assert "out of date" in capsys.readouterr().err
    assert script["main"](["--out", str(out)]) == 0
    assert out.read_text() == config_reference()
    assert script["main"](["--out", str(out), "--check"]) == 0
    out.write_text(config_reference().replace("Independent runs", "Runs"))
    assert script["main"](["--out", str(out), "--check"]) == 1


def test_every_field_has_a_row_with_a_meaning_and_numbers_a_unit():
    assert reference_problems() == []
    tables = all_entries()
    exp = ExperimentConfig()
    for prefix, cls in EXPERIMENT_SECTIONS:  # every field of every nested section, with its default
        rows = {r.key: r for r in tables[prefix[:-1] or "experiment"]}
        instance = exp if not prefix else getattr(exp, prefix[:-1])
        for f in dataclasses.fields(cls):
            row = rows[prefix + f.name]
            assert row.meaning, row.key
            assert f"| `{row.key}` |" in PAGE.read_text()
            if not dataclasses.is_dataclass(getattr(instance, f.name)):
                assert row.default in PAGE.read_text()
    assert {r.key for r in tables["suite"]} == {f.name for f in dataclasses.fields(SuiteConfig)}


def test_a_field_without_documentation_or_unit_is_reported():
    @dataclass
    class Section:
        documented: float = 1.0
        """Something, in seconds."""
        bare: int = 3
        listed: list[float] = field(default_factory=list)  # a meaning on its line

    rows = config_entries(Section, Section(), "new.")
    problems = reference_problems({"experiment": rows})
    assert "new.bare has no meaning (document the field in its class)" in problems
    assert "new.bare has no unit (add it to UNITS)" in problems
    assert "new.documented has no unit (add it to UNITS)" in problems
    assert not any(p.startswith("new.documented has no meaning") for p in problems)
    assert {r.key: r.meaning for r in rows}["new.listed"] == "a meaning on its line"


def test_a_nested_section_without_a_table_is_reported(monkeypatch):
    import safe_rl.training.config_reference as ref

    monkeypatch.setattr(ref, "EXPERIMENT_SECTIONS", tuple(s for s in EXPERIMENT_SECTIONS if s[0] != "cacla."))
    assert any(p.startswith("section cacla has no table") for p in ref.reference_problems())


def test_units_of_the_parameters_are_stated():
    rows = {r.key: r for rows in all_entries().values() for r in rows}
    for key in ("sarsa.values", "cacla.actor_init"):
        assert rows[key].unit == "param_unit" and "param_unit" in rows[key].meaning
    for key in ("cacla.sigma_start", "cacla.sigma_end"):  # added to w as they are (agents.py, exploration.py)
        assert "not scaled" in rows[key].unit
    text = PAGE.read_text()
    assert "in units of the\nsystem's `param_unit`" in text or "in units of the system's `param_unit`" in text


def test_system_attributes_are_documented_where_the_api_page_reads_them():
    griffe = pytest.importorskip("griffe")
    docs = field_docs(ControlAffineSystem)
    cls = griffe.load("safe_rl.systems.base")["ControlAffineSystem"]
    for name in SYSTEM_ATTRIBUTES:
        assert docs[name], name
        member = cls.members[name]
        assert member.docstring is not None and member.docstring.value.strip(), name  # mkdocstrings shows it
    config = griffe.load("safe_rl.training.config")
    for prefix, cls_ in EXPERIMENT_SECTIONS:
        if cls_.__module__ != "safe_rl.training.config":
            continue
        for f in dataclasses.fields(cls_):
            assert config[cls_.__name__].members[f.name].docstring is not None, f"{prefix}{f.name}"


def test_the_page_is_in_the_site_nav():
    assert "config.md" in (ROOT / "mkdocs.yml").read_text()
