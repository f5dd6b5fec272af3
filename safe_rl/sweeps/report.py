"""A sweep's outputs: one row per point (CSV and Markdown) and the main effect of each swept key."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from safe_rl.sweeps.spec import SweepPoint, get_value
from safe_rl.training.records import TrialRecords

COLUMNS = ("point", "base", "mean", "std", "min", "max", "auc_mean", "paper", "violations", "corrections",
           "truncated_all", "runs", "trials", "seconds")


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def point_row(point: SweepPoint, records: TrialRecords, seconds: float, swept: list[str]) -> dict:
    """The summary of a finished point: last-trial statistics, the learning curve's area, counts.

    ``auc_mean`` is the area under the mean learning curve divided by the number of trials: the
    end-time averaged over every trial and run (truncated trials left out), lower is better.
    """
    s = records.summary()
    e = records.end_time.numpy()
    with np.errstate(all="ignore"):
        auc = float(np.nanmean(e)) if np.isfinite(e).any() else float("nan")
    return {"point": point.name, "base": point.base, "index": point.index, "overrides": point.overrides,
            "paper": point.config.paper_end_time,
            "values": {k: get_value(point.config, k) for k in swept},
            "mean": _finite(s["mean"]), "std": _finite(s["std"]), "min": _finite(s["min"]), "max": _finite(s["max"]),
            "auc_mean": _finite(auc), "violations": s["violations"], "corrections": s["corrections"],
            "truncated_all": s["truncated_all"], "runs": s["runs"], "trials": int(e.shape[1]),
            "seconds": round(float(seconds), 2),
            "curve": [_finite(v) for v in _nanmean_columns(e)]}


def _nanmean_columns(e: np.ndarray) -> np.ndarray:
    with np.errstate(all="ignore"):
        ok = np.isfinite(e)
        return np.where(ok.any(0), np.nansum(e, 0) / np.maximum(ok.sum(0), 1), np.nan)


def cell(value) -> str:
    """A table cell: ``–`` for nothing, a float to 4 significant digits, anything else as text."""
    if value is None:
        return "–"
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def has_paper(rows: list[dict]) -> bool:
    """Whether any point's experiment names the paper's end-time (``paper_end_time``): only then do
    the summaries carry the paper's columns (a system of your own has no paper)."""
    return any(r["paper"] is not None for r in rows)


def write_summary(rows: list[dict], swept: list[str], out_dir: Path) -> None:
    """``summary.csv`` (every column, full precision) and ``summary.md`` (rounded); the paper's value
    and the ratio to it only where some experiment names one (:func:`has_paper`)."""
    paper = has_paper(rows)
    columns = [c for c in COLUMNS[2:] if paper or c != "paper"]
    with open(out_dir / "summary.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["point", "base", *swept, *columns])
        for r in rows:
            w.writerow([r["point"], r["base"], *[r["values"].get(k) for k in swept],
                        *["" if r[c] is None else r[c] for c in columns]])
    head = ["point", "base", *swept, "trial-last end-time (s)", "min", "max", "mean over all trials",
            *(["paper (s)", "ours / paper"] if paper else []), "violations", "corrections"]
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for r in rows:
        last = "–" if r["mean"] is None else f"{r['mean']:.2f} ± {r['std']:.2f}"
        ratio = "–" if r["paper"] is None or r["mean"] is None else f"{r['mean'] / r['paper']:.3f}"
        cells = [r["point"], r["base"], *[cell(r["values"].get(k)) for k in swept], last, cell(r["min"]),
                 cell(r["max"]), cell(r["auc_mean"]), *([cell(r["paper"]), ratio] if paper else []),
                 str(r["violations"]), str(r["corrections"])]
        lines.append("| " + " | ".join(cells) + " |")
    (out_dir / "summary.md").write_text("\n".join(lines) + "\n")


def paper_fit(rows: list[dict], same_as: dict[str, str], indices: int) -> list[dict]:
    """Per point of the file, how close its rows come to the paper's values, best first.

    For each point index: every base's trial-last mean (a base the point was not trained for
    uses the point that stands in for it), the sum of squared relative errors, the largest
    relative error and whether the experiments rank in the paper's order. Empty unless every
    base names its ``paper_end_time``.
    """
    by_name = {r["point"]: r for r in rows}
    bases = list(dict.fromkeys(r["base"] for r in rows))
    paper = {r["base"]: r["paper"] for r in rows}
    if not rows or any(paper[b] is None for b in bases):
        return []
    fits = []
    for i in range(indices):
        ours = {}
        for b in bases:
            name = f"{b}-p{i:03d}"
            r = by_name.get(same_as.get(name, name))
            ours[b] = None if r is None else r["mean"]
        if any(v is None for v in ours.values()):
            continue
        rel = {b: ours[b] / paper[b] - 1.0 for b in bases}
        order = sorted(bases, key=lambda b: ours[b]) == sorted(bases, key=lambda b: paper[b])
        overrides = next((r["overrides"] for r in rows if r["index"] == i and r["overrides"]), {})
        fits.append({"index": i, "overrides": overrides, "means": ours, "relative_error": rel,
                     "sse": sum(e * e for e in rel.values()), "max_abs": max(abs(e) for e in rel.values()),
                     "paper_order": order, "fastest": min(bases, key=lambda b: ours[b])})
    return sorted(fits, key=lambda f: f["sse"])


def write_paper_fit(fits: list[dict], out_dir: Path) -> None:
    """``paper_fit.md``: one row per point, closest to the paper first (nothing if no fit)."""
    if not fits:
        return
    bases = list(fits[0]["means"])
    head = ["point", "overrides", *bases, "Σ (rel. error)²", "max |rel. error|", "paper's order", "fastest"]
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for f in fits:
        what = ", ".join(f"{k}={v}" for k, v in f["overrides"].items()) or "(the base)"
        cells = [f"p{f['index']:03d}", what, *[f"{f['means'][b]:.2f} ({f['relative_error'][b]:+.0%})" for b in bases],
                 f"{f['sse']:.4f}", f"{f['max_abs']:.0%}", "yes" if f["paper_order"] else "no", f["fastest"]]
        lines.append("| " + " | ".join(cells) + " |")
    (out_dir / "paper_fit.md").write_text("\n".join(lines) + "\n")


def main_effects(rows: list[dict], key: str) -> dict[str, list[tuple[object, float]]]:
    """Per base experiment, ``(value, mean trial-last end-time)`` over the points with that value of ``key``."""
    out: dict[str, dict] = {}
    for r in rows:
        if r["mean"] is None:
            continue
        value = r["values"].get(key)
        value = tuple(value) if isinstance(value, list) else value
        out.setdefault(r["base"], {}).setdefault(value, []).append(r["mean"])
    return {base: [(v, float(np.mean(ms))) for v, ms in _sorted(values.items())] for base, values in out.items()}


def _sorted(items):
    items = list(items)
    try:
        return sorted(items, key=lambda kv: kv[0])
    except TypeError:  # mixed kinds: keep first-seen order
        return items


def write_effects(rows: list[dict], swept: list[str], path: Path) -> None:
    """One panel per swept key: the mean trial-last end-time at each of its values, a line per base."""
    if not swept:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = min(3, len(swept))
    nrows = math.ceil(len(swept) / cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(4.2 * cols, 3.2 * nrows), squeeze=False)
    for ax, key in zip(axes.flat, swept):
        effects = main_effects(rows, key)
        labels = []
        for pairs in effects.values():
            labels += [str(v) for v, _ in pairs if str(v) not in labels]
        for base, pairs in effects.items():
            ax.plot([labels.index(str(v)) for v, _ in pairs], [m for _, m in pairs], "o-", label=base)
        ax.set_xticks(range(len(labels)), labels, rotation=30 if len(labels) > 4 else 0, fontsize=8)
        ax.set_title(key, fontsize=9)
        ax.set_ylabel("trial-last end-time (s)", fontsize=8)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(swept):]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
