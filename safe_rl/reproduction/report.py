"""Table 1 (CSV and Markdown) and Figures 2–4 from the records of a suite."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from safe_rl.training.config import ExperimentConfig
from safe_rl.training.records import TrialRecords


def table_rows(configs: list[ExperimentConfig], records: dict[str, TrialRecords]) -> list[dict]:
    """One row per experiment: last-trial end-time statistics, violations, the paper's value."""
    rows = []
    for c in configs:
        s = records[c.name].summary()
        rows.append({"experiment": c.name, "runs": s["runs"], "mean": s["mean"], "std": s["std"], "min": s["min"],
                     "max": s["max"], "paper": c.paper_end_time, "violations": s["violations"],
                     "corrections": s["corrections"], "truncated_last": s["truncated_last"],
                     "truncated_all": s["truncated_all"], "lane_steps": s["steps"],
                     "trials": int(records[c.name].end_time.shape[1])})
    return rows


def write_table(rows: list[dict], baselines: list[tuple[str, float]], out_dir: Path,
                bounds: list[tuple[str, float]] = ()) -> None:
    """``table1.csv`` and ``table1.md`` (ours beside the paper's, constant controllers, bounds)."""
    with open(out_dir / "table1.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["experiment", "runs", "end_time_mean", "end_time_std", "end_time_min", "end_time_max",
                    "paper_end_time", "violations"])
        for r in rows:
            w.writerow([r["experiment"], r["runs"], f"{r['mean']:.4f}", f"{r['std']:.4f}", f"{r['min']:.4f}",
                        f"{r['max']:.4f}", "" if r["paper"] is None else f"{r['paper']:.2f}", r["violations"]])
    trials = {r["trials"] for r in rows}
    last = f"trial-{trials.pop()}" if len(trials) == 1 else "last-trial"  # the trial the statistics are of
    lines = [f"| experiment | runs | {last} end-time, mean ± std (s) | min | max | paper (s) | ours / paper |"
             " violations | corrections | truncated (all trials) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        ratio = "" if r["paper"] is None or math.isnan(r["mean"]) else f"{r['mean'] / r['paper']:.3f}"
        paper = "" if r["paper"] is None else f"{r['paper']:.2f}"
        lines.append(f"| {r['experiment']} | {r['runs']} | {r['mean']:.2f} ± {r['std']:.2f} | {r['min']:.2f} | "
                     f"{r['max']:.2f} | {paper} | {ratio} | {r['violations']} | {r['corrections']} | "
                     f"{r['truncated_all']} |")
    for label, end in baselines:
        lines.append(f"| {label} | – | {end:.2f} | – | – | – | – | 0 | 0 | 0 |")
    for label, end in bounds:
        cell = label.replace("|", "\\|")  # a torque bound |u| would split the Markdown cell
        lines.append(f"| {cell} | – | {end:.2f} | – | – | – | – | – | – | – |")
    (out_dir / "table1.md").write_text("\n".join(lines) + "\n")


def _envelope(ax, rec: TrialRecords, title: str) -> None:
    e = rec.end_time.numpy()
    trials = np.arange(1, e.shape[1] + 1)
    with np.errstate(all="ignore"):
        ax.plot(trials, np.nanmax(e, 0), lw=0.6, color="tab:red", label="max")
        ax.plot(trials, np.nanmean(e, 0), lw=0.9, color="black", label="mean")
        ax.plot(trials, np.nanmin(e, 0), lw=0.6, color="tab:blue", label="min")
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("trial")
    ax.set_ylabel("end-time (s)")
    ax.grid(alpha=0.3)


def plot_learning_curve(records: TrialRecords, out_png: str | Path, title: str,
                        references: list[tuple[str, float]] = (), figsize: tuple[float, float] = (6.4, 3.6)) -> None:
    """Min/mean/max end-time per trial over the runs, with horizontal reference lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=figsize)
    _envelope(ax, records, title)
    styles = ("--", ":", "-.")
    for i, (label, value) in enumerate(references):
        ax.axhline(value, color="grey", lw=0.9, ls=styles[i % len(styles)], label=f"{label} ({value:.2f} s)")
    ax.legend(fontsize=7 if references else 8)
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)


def write_figures(configs: list[ExperimentConfig], records: dict[str, TrialRecords], out_dir: Path,
                  u_max: float) -> None:
    """fig2 (SARSA 1–4), fig3 (CACLA), fig4 (w in a last-trial run, CACLA vs SARSA 3)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sarsa = [c for c in configs if c.algorithm == "sarsa"]
    cacla = [c for c in configs if c.algorithm == "cacla"]
    if sarsa:
        cols = 2 if len(sarsa) > 1 else 1
        rows = math.ceil(len(sarsa) / cols)
        fig, axes = plt.subplots(rows, cols, figsize=(10, 3.2 * rows), squeeze=False)
        for ax, c in zip(axes.flat, sarsa):
            vals = ", ".join(f"{v:g}" for v in c.sarsa.values)
            _envelope(ax, records[c.name], f"{c.name}: w ∈ {{{vals}}}·u_max")
        for ax in list(axes.flat)[len(sarsa):]:
            ax.axis("off")
        axes.flat[0].legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out_dir / "fig2.png", dpi=110)
        plt.close(fig)
    if cacla:
        plot_learning_curve(records[cacla[0].name], out_dir / "fig3.png", f"{cacla[0].name}: any w > 0",
                            figsize=(6, 3.6))
    ref = next((c for c in sarsa if c.name == "sarsa3"), sarsa[0] if sarsa else None)
    if cacla and ref is not None:
        fig, ax = plt.subplots(figsize=(7, 3.6))
        for c, style in ((cacla[0], "-"), (ref, ":")):
            w = records[c.name].last_trial_w[0].numpy()
            w = w[~np.isnan(w)]
            t = 0.25 * np.arange(len(w))
            ax.step(t, w, where="post", ls=style, label=f"{c.name} (run 1, last trial)")
        ax.axhline(u_max, color="grey", lw=0.8, ls="--", label="u_max")
        ax.set_xlabel("time (s)")
        ax.set_ylabel("w")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(out_dir / "fig4.png", dpi=110)
        plt.close(fig)
