"""What a search writes and reports: ``search.csv``/``.md``, ``best.yaml`` and what ASHA saved
(the rows come from :func:`safe_rl.sweeps.search.run_search`, one per sample)."""

from __future__ import annotations

import csv
import dataclasses
from pathlib import Path

import yaml

from safe_rl.files import write_atomically
from safe_rl.sweeps.report import cell
from safe_rl.sweeps.search_spec import SearchSpec
from safe_rl.training.config import ExperimentConfig

#: the metric Tune optimizes (``mode="min"``) and ASHA's time attribute
METRIC, TIME = "end_time", "trials"


def _write_text(path: Path, text: str) -> None:
    write_atomically(path, lambda fh: fh.write(text.encode()))


def savings(spec: SearchSpec, rows: list[dict]) -> dict:
    """What ran, counted from the rows, and the training trials ASHA saved against training every
    sample to the end: ``samples x trials - sum of the rows' trials``.

    Examples:
        >>> from safe_rl.sweeps.search_spec import load_search
        >>> spec = load_search("configs/sweeps/search_cacla.yaml")
        >>> rows = [{"trials": 30, "stopped_early": False, "lane_steps": 9000}] * 2 + \\
        ...        [{"trials": 5, "stopped_early": True, "lane_steps": 1700}] * 10
        >>> s = savings(spec, rows)
        >>> s["trials_ran"], s["trials_saved"], s["line"]
        (110, 250, 'ASHA stopped 10 of 12 samples early: 110 of 360 training trials ran, 250 saved (69%); 35,000 lane-steps ran')
    """
    total = spec.samples * spec.trials
    ran = sum(r["trials"] for r in rows)
    stopped = sum(r["stopped_early"] for r in rows)
    lane_steps = sum(r["lane_steps"] for r in rows)
    if spec.asha is None:
        line = (f"no scheduler: all {len(rows)} samples trained their {spec.trials} training trials ({ran:,}); "
                f"{lane_steps:,} lane-steps ran")
    else:
        line = (f"ASHA stopped {stopped} of {len(rows)} samples early: {ran:,} of {total:,} training trials ran, "
                f"{total - ran:,} saved ({(total - ran) / total:.0%}); {lane_steps:,} lane-steps ran")
    return {"samples": len(rows), "trials_per_sample": spec.trials, "trials_all": total, "trials_ran": ran,
            "trials_saved": total - ran, "stopped_early": stopped, "lane_steps_ran": lane_steps,
            "scheduler": "none" if spec.asha is None else "asha", "line": line}


def best_row(spec: SearchSpec, rows: list[dict]) -> dict:
    """The sample with the lowest metric among those trained to the end (a stopped sample's metric
    is over earlier trials, so it is not compared)."""
    done = [r for r in rows if not r["stopped_early"]]
    if not done:
        raise RuntimeError("no sample trained every trial")
    return min(done, key=lambda r: r[METRIC])


def write_best(spec: SearchSpec, row: dict, path: Path) -> ExperimentConfig:
    """``best.yaml``: the best sample as a complete experiment file (:func:`~safe_rl.training.load_experiment`
    loads it to the same config); returns that config."""
    cfg = spec.config(row["values"], name=row["sample"])
    values = ", ".join(f"{k}={v!r}" for k, v in row["values"].items())
    header = (f"# The best sample of the search {spec.path} (digest {spec.digest}): {values}\n"
              f"# mean end-time over each run's last {spec.window} trials: {row[METRIC]:.4f} s\n"
              f"#   safe-rl train {path.name} --out runs\n")
    _write_text(path, header + yaml.safe_dump(dataclasses.asdict(cfg), sort_keys=False, default_flow_style=None))
    return cfg


COLUMNS = (METRIC, "trials", "stopped_early", "violations", "corrections", "lane_steps", "seconds", "tune_trial")


def write_table(spec: SearchSpec, rows: list[dict], best: dict, saved: dict, out_dir: Path) -> None:
    """``search.csv`` (full precision) and ``search.md`` (rounded, with the best sample and the
    savings line)."""
    keys = list(spec.space)

    def write_csv(fh) -> None:
        import io

        text = io.StringIO(newline="")
        w = csv.writer(text)
        w.writerow(["sample", *keys, *COLUMNS])
        for r in rows:
            w.writerow([r["sample"], *[r["values"][k] for k in keys], *[r[c] for c in COLUMNS]])
        fh.write(text.getvalue().encode())

    write_atomically(out_dir / "search.csv", write_csv)
    head = ["sample", *keys, f"end-time, last {spec.window} trials (s)", "training trials", "stopped early",
            "violations", "corrections", "lane-steps"]
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for r in rows:
        name = f"**{r['sample']}**" if r is best else r["sample"]
        cells = [name, *[cell(r["values"][k]) for k in keys], f"{r[METRIC]:.2f}", str(r["trials"]),
                 "yes" if r["stopped_early"] else "no", str(r["violations"]), str(r["corrections"]),
                 f"{r['lane_steps']:,}"]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", f"best: {best['sample']} ({best[METRIC]:.2f} s), written to best.yaml", saved["line"]]
    _write_text(out_dir / "search.md", "\n".join(lines) + "\n")
