"""Find a measured figure stated in more than one document.

A figure is a number with a unit of time or speed (``µs``, ``ms``, ``s``, ``min``, ``h``,
``lane-steps/s``, ``×``), e.g. ``278–336 s``, ``37 894 lane-steps / s``, ``28.5×``. Each measured
figure should live in one document, next to the command that prints it, and every other place
should link to it; so the same figure in two documents is reported, unless it is a definition
(a constant of the model, not a measurement) listed in :data:`DEFINITIONS` with its reason.

    python scripts/repeated_figures.py [ROOT]

prints one line per repeated figure (``figure: doc:line, doc:line``) and exits with status 1 if
there is any, 0 otherwise. The documents are ``README.md``, ``REPRODUCTION.md`` and
``docs/*.md`` under ``ROOT`` (default: this repository).
"""

from __future__ import annotations

import re
import sys
from collections import defaultdict
from pathlib import Path

#: figures that are definitions, not measurements: the same constant may be named wherever it helps
DEFINITIONS = {
    "0.25 s": "the pendulum's decision interval (the paper's 4 Hz)",
    "0.1 s": "the double integrator's decision interval",
    "400 s": "the pendulum's trial limit, 1600 decisions of 0.25 s",
    "20.50 s": "the paper's CACLA end-time (Table 1 of the paper), quoted beside ours",
}

_NUMBER = r"\d+(?:[ \u202f\u2009]\d{3})*(?:\.\d+)?"
_UNIT = r"(?:µs|us|ms|min|h|s|lane-steps ?/ ?s|×)"
#: a number, or a range / ± pair of two, then a unit (``6 min 20 s`` is one figure); not part of a
#: longer word or number
FIGURE = re.compile(rf"(?<![\w.\-−]){_NUMBER}(?:\s?(?:–|-|±)\s?{_NUMBER})?\s?{_UNIT}(?:\s\d+ s)?(?![\w/])")


def normalise(figure: str) -> str:
    """One spelling per figure: thousands separators and spaces around the range sign folded,
    one space before the unit (``×`` follows the number directly)."""
    text = re.sub(r"lane-steps ?/ ?s", "lane-steps/s", figure)
    text = re.sub(r"(?<=\d)[ \u202f\u2009](?=\d{3}\b)", "", text)
    text = re.sub(r"(?<=\d)\s*(–|-|±)\s*(?=\d)", lambda m: "–" if m.group(1) in "–-" else " ± ", text)
    text = re.sub(r"\s*(µs|us|ms|min|h|s|lane-steps/s)$", r" \1", text)
    return re.sub(r"\s*×$", "×", text)


def documents(root: Path) -> list[Path]:
    """The documents checked, under ``root``."""
    found = [root / "README.md", root / "REPRODUCTION.md", *sorted((root / "docs").glob("*.md"))]
    return [p for p in found if p.is_file()]


def figures(text: str) -> list[tuple[int, str]]:
    """``(line, figure)`` of every figure in ``text`` (normalised), in order.

    Examples:
        >>> figures("took 278–336 s, or 37 894 lane-steps / s (28.5×); rtol 1e-6; 6 min 20 s")
        [(1, '278–336 s'), (1, '37894 lane-steps/s'), (1, '28.5×'), (1, '6 min 20 s')]
    """
    return [(n, normalise(m.group(0))) for n, line in enumerate(text.splitlines(), 1)
            for m in FIGURE.finditer(line)]


def repeated(root: Path) -> dict[str, list[str]]:
    """Each figure (not a definition) stated in more than one document: its places, ``doc:line``."""
    places: dict[str, dict[str, int]] = defaultdict(dict)
    for path in documents(root):
        name = path.relative_to(root).as_posix()
        for line, fig in figures(path.read_text(encoding="utf-8")):
            places[fig].setdefault(name, line)
    return {fig: [f"{doc}:{line}" for doc, line in docs.items()] for fig, docs in sorted(places.items())
            if len(docs) > 1 and fig not in DEFINITIONS}


def main(argv: list[str]) -> int:
    root = Path(argv[0]) if argv else Path(__file__).resolve().parent.parent
    found = repeated(root)
    for fig, where in found.items():
        print(f"{fig}: {', '.join(where)}")
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
