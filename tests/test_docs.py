"""The docs: the site builds without a warning, and what README and docs/ name exists."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PAGES = [ROOT / "README.md", ROOT / "REPRODUCTION.md", *sorted((ROOT / "docs").glob("*.md"))]


@pytest.mark.skipif(shutil.which("mkdocs", path=str(Path(sys.executable).parent)) is None,
                    reason="mkdocs is installed by the test extra")
def test_the_docs_site_builds_without_warnings(tmp_path):
    mkdocs = Path(sys.executable).parent / "mkdocs"
    res = subprocess.run([str(mkdocs), "build", "--strict", "-d", str(tmp_path / "site")], cwd=ROOT,
                         capture_output=True, text=True, timeout=300, env={"NO_MKDOCS_2_WARNING": "1",
                                                                              "PATH": "/usr/bin:/bin"})
    assert res.returncode == 0, res.stderr[-3000:]
    assert "WARNING" not in res.stderr, res.stderr[-3000:]
    for page in ("index.html", "reproduction/index.html", "api/index.html", "sweeps/index.html", "config/index.html"):
        assert (tmp_path / "site" / page).stat().st_size > 0, page
    api = (tmp_path / "site" / "api" / "index.html").read_text()
    assert "RBFNetwork" in api and "CACLALoss" in api and "run_sweep" in api
    assert "check_system" in api and "ConstrainedEnv" in api and "descent_allowance" in api
    assert "lyapunov_slack" in (tmp_path / "site" / "config" / "index.html").read_text()


def test_every_path_and_command_the_docs_name_exists():
    from safe_rl.cli import build_parser

    commands = set(build_parser()._subparsers._group_actions[0].choices)
    for page in PAGES:
        text = page.read_text()
        for cmd in re.findall(r"safe-rl ([a-z]+)", text):
            assert cmd in commands, f"{page.name}: safe-rl {cmd}"
        for path in re.findall(r"`((?:configs|examples|benchmarks|safe_rl|tests|scripts|docs)/[\w./-]+?)`", text):
            assert (ROOT / path).exists(), f"{page.name}: {path}"
        for link in re.findall(r"\]\(([^)#:]+)(?:#[^)]*)?\)", text):
            target = page.parent / link
            if page.parent.name == "docs" and link in ("index.md", "reproduction.md"):
                continue  # the site's pages made from README.md and REPRODUCTION.md
            assert target.exists(), f"{page.name}: link {link}"
