"""``safe-rl sweep``: train every point of a sweep file on Ray, resumably, then tabulate.

Layout of ``--out``::

    sweep.json             the sweep's digest and points (written first; --resume checks it)
    <point>/checkpoint.pt  while a point trains
    <point>/records.npz    its per-trial records, once finished
    <point>/result.json    its summary, written last: a point with one is finished
    summary.csv/.md        one row per point
    effects.png            the main effect of each swept key
    paper_fit.md           per point of the file, how close the experiments come to the paper's
                           values (when every base experiment names one), closest first

``--out`` may also be a storage URI (:mod:`safe_rl.execution.storage`): the same files, there.

Finished points are never trained again: a resumed sweep (``--resume``, e.g. after
``kill -9`` of the driver) trains the unfinished ones from their last checkpoints and leaves the
finished points' files as they were.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

from safe_rl.files import read_regular_file, write_json
from safe_rl.execution.engine import MemberResult
from safe_rl.execution.faults import NODE_WAIT_SECONDS
from safe_rl.execution.ray_session import connect
from safe_rl.execution.runner import experiment_paths, train_planned, write_records
from safe_rl.execution.storage import Storage
from safe_rl.sweeps.report import paper_fit, point_row, write_effects, write_paper_fit, write_summary
from safe_rl.sweeps.spec import Sweep, SweepPoint, load_sweep

log = logging.getLogger(__name__)

MANIFEST = "sweep.json"
#: a manifest or a point's result.json is a few kB: a larger one (or a device, a FIFO) is not ours
MAX_MANIFEST_BYTES = 10_000_000


def _manifest(sweep: Sweep) -> dict:
    return {"sweep": str(sweep.path), "digest": sweep.digest, "swept": sweep.swept,
            "points": [{"name": p.name, "base": p.base, "overrides": p.overrides} for p in sweep.points]}


def _check_out(out_dir: Path, sweep: Sweep, resume: bool, shown: str | None = None) -> None:
    """Refuse to mix two sweeps in one folder, or to start over on a sweep without --resume
    (``shown``: how to name the folder, e.g. the URI it mirrors)."""
    shown = shown or str(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"--out {shown} is a file, not a folder")
    manifest = out_dir / MANIFEST
    if not manifest.exists():
        if resume:
            raise ValueError(f"--resume: no sweep in {shown} (no {MANIFEST})")
        if out_dir.is_dir() and any(out_dir.iterdir()):
            raise ValueError(f"--out {shown} is not empty; give a new folder for a new sweep")
        return
    if not resume:
        raise ValueError(f"{shown} holds a sweep already; --resume continues it (or give a new folder)")
    try:
        digest = json.loads(read_regular_file(manifest, MAX_MANIFEST_BYTES))["digest"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ValueError(f"--resume: {shown}/{MANIFEST} is unreadable ({err}); it was not written by safe-rl "
                         f"sweep") from None
    if digest != sweep.digest:
        raise ValueError(f"--resume: {sweep.path} defines other points than the sweep in {shown} "
                         f"(digest {sweep.digest} vs {digest}); give a new folder for a changed sweep")


def finished(out_dir: Path, point: SweepPoint) -> dict | None:
    """The point's ``result.json`` if it finished (and its records are there), else ``None``."""
    records, _ = experiment_paths(out_dir, point.name)
    result = records.parent / "result.json"
    if not (result.is_file() and records.is_file()):
        return None
    try:
        return json.loads(read_regular_file(result, MAX_MANIFEST_BYTES))
    except (OSError, ValueError):
        return None


#: what the sweep writes besides each point's folder, once every point finished
REPORTS = ("summary.csv", "summary.md", "effects.png", "paper_fit.md")


def run_sweep(path: str | Path, out_dir: str | Path | Storage, *, resume: bool = False, address: str | None = None,
              workers: int | None = None, device: str = "cpu", progress: bool = True,
              node_wait: float = NODE_WAIT_SECONDS) -> list[dict]:
    """Train every unfinished point of the sweep at ``path`` into ``out_dir`` (a folder, a storage
    URI or a :class:`~safe_rl.execution.storage.Storage`); one row per point.

    Points that differ only in seed, runs (or SARSA's values) train as blocks of lanes of one
    env (:mod:`safe_rl.training.lane_groups`); the groups run as Ray tasks
    (:func:`safe_rl.execution.engine.run_groups`) in :func:`~safe_rl.execution.schedule.start_order`.

    A few seconds, plus Ray's start:

    Examples:
        >>> rows = run_sweep("configs/sweeps/smoke.yaml", "/tmp/smoke-sweep")  # doctest: +SKIP
    """
    sweep = load_sweep(path)
    storage = Storage.of(out_dir)
    storage.pull()
    out_dir = storage.local
    _check_out(out_dir, sweep, resume, shown=str(storage))
    for p in sweep.points:  # every point's folder inside --out, before anything is written
        experiment_paths(out_dir, p.name)
    cpus = workers or (None if address else max(1, os.cpu_count() or 1))
    connect(address, workers if address else cpus)  # a bad --address fails before anything is written
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ValueError(f"--out {storage}: cannot create it ({err.strerror})") from None
    if not (out_dir / MANIFEST).exists():
        write_json(out_dir / MANIFEST, _manifest(sweep))
        storage.push(out_dir / MANIFEST)
    by_name = {p.name: p for p in sweep.points}
    todo = [p for p in sweep.points if finished(out_dir, p) is None]
    log.info("%d of %d points to train", len(todo), len(sweep.points))

    def keep(results: list[MemberResult]) -> None:
        write_records(storage, results)
        for r in results:
            folder = experiment_paths(out_dir, r.config.name)[0].parent
            write_json(folder / "result.json", {**point_row(by_name[r.config.name], r.records, r.seconds,
                                                             sweep.swept),
                                                 "node": r.node, "attempt": r.attempt, "resumed_from": r.resumed_from})
            storage.push(folder / "result.json")  # last: a point with a result.json is finished

    if todo:
        train_planned([p.config for p in todo], storage, workers=cpus, resume=True, device=device,
                      progress=progress, address=address, on_result=keep, node_wait=node_wait)
    rows = [finished(out_dir, p) for p in sweep.points]
    missing = [p.name for p, r in zip(sweep.points, rows) if r is None]
    if missing:
        raise RuntimeError(f"points without results after the sweep: {', '.join(missing)}")
    write_summary(rows, sweep.swept, out_dir)
    write_effects(rows, sweep.swept, out_dir / "effects.png")
    write_paper_fit(paper_fit(rows, sweep.same_as, sweep.indices), out_dir)
    storage.push(*(out_dir / name for name in REPORTS if (out_dir / name).is_file()))
    return rows
