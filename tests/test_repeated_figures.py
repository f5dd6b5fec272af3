"""Each measured figure is stated in one document (``scripts/repeated_figures.py``)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("repeated_figures", ROOT / "scripts" / "repeated_figures.py")
repeated_figures = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(repeated_figures)


def test_no_measured_figure_is_stated_in_two_documents():
    found = repeated_figures.repeated(ROOT)
    assert not found, "the same figure in several documents (state it once, link to it elsewhere): " + "; ".join(
        f"{fig} at {', '.join(where)}" for fig, where in found.items())


def test_a_figure_written_twice_is_found_however_it_is_spelled(tmp_path):
    (tmp_path / "docs").mkdir()
    (tmp_path / "README.md").write_text("The suite takes 278–336 s; 37 894 lane-steps / s; 28.5×.\n")
    (tmp_path / "REPRODUCTION.md").write_text("Once: 278 - 336 s.\n\nAgain: 278-336 s.\n")
    (tmp_path / "docs" / "speed.md").write_text("| a | 37894 lane-steps/s |\n| b | 28.5× |\n")
    found = repeated_figures.repeated(tmp_path)
    assert found == {"278–336 s": ["README.md:1", "REPRODUCTION.md:1"],
                     "28.5×": ["README.md:1", "docs/speed.md:2"],
                     "37894 lane-steps/s": ["README.md:1", "docs/speed.md:1"]}
    assert repeated_figures.main([str(tmp_path)]) == 1


def test_definitions_numbers_without_units_and_repeats_in_one_document_pass(tmp_path):
    (tmp_path / "README.md").write_text("Decisions every 0.25 s; rtol 1e-6; 20 runs; 19.08 s and 19.08 s.\n")
    (tmp_path / "REPRODUCTION.md").write_text("Each 0.25 s decision; rtol 1e-6; 20 runs; 19.081 s; x19.08 s.\n")
    assert "0.25 s" in repeated_figures.DEFINITIONS
    assert repeated_figures.repeated(tmp_path) == {}
    assert repeated_figures.main([str(tmp_path)]) == 0
