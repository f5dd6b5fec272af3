"""mkdocs hook: the repository's README.md and REPRODUCTION.md as the site's home and reproduction pages.

They are written for reading on their own (links into ``docs/``); here those links are made
relative to the site. The files stay the single source: nothing is copied into ``docs/``.
"""

from __future__ import annotations

from pathlib import Path

from mkdocs.structure.files import File

PAGES = {"README.md": "index.md", "REPRODUCTION.md": "reproduction.md"}


def _site_links(text: str) -> str:
    for source, page in PAGES.items():
        text = text.replace(f"]({source}", f"]({page}")
    return text.replace("](docs/", "](")


def on_files(files, config):
    root = Path(config["config_file_path"]).parent
    for source, page in PAGES.items():
        files.append(File.generated(config, page, content=_site_links((root / source).read_text())))
    return files
