"""Sweeps on a real multi-node Ray cluster (Ray's own ``ray.cluster_utils.Cluster``: a head
without CPUs and worker nodes of one CPU each, on this machine), through the CLI with
``--address`` and ``--out`` as a ``file://`` URI: records equal a run alone, bitwise; groups are
spread over the nodes; a lost node's group resumes elsewhere from its checkpoint; a driver killed
with ``kill -9`` or stopped by a cluster without capacity is finished by ``--resume``."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from safe_rl.sweeps.spec import load_sweep
from safe_rl.training import train
from safe_rl.training.records import TrialRecords

pytestmark = pytest.mark.slow

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
#: three points that cannot share an env (each its own group), checkpointing every trial
SWEEP = ("overrides: {runs: 1, trials: %d, checkpoint_every: 1, integrator.compile: false, compile: false}\n"
         "vary: {rbf.width_scale: [0.7, 2.0]}\n")
NAMES = ["cacla-p000", "cacla-p001", "cacla-p002"]
TRIALS = 8


def _cluster(workers: int):
    from ray.cluster_utils import Cluster

    cluster = Cluster(initialize_head=True, connect=False, head_node_args={"num_cpus": 0})
    nodes = [cluster.add_node(num_cpus=1) for _ in range(workers)]
    cluster.wait_for_nodes()
    return cluster, nodes


@pytest.fixture
def sweep(tmp_path) -> Path:
    path = tmp_path / "sweep.yaml"
    path.write_text(f"base: {CONFIGS / 'cacla.yaml'}\n" + SWEEP % TRIALS)
    return path


def _command(sweep: Path, out: Path, address: str, *extra: str) -> list[str]:
    return [sys.executable, "-m", "safe_rl.cli", "sweep", str(sweep), "--out", f"file://{out}", "--address",
            address, "--no-progress", "--no-check", "--json", *extra]


#: every sweep of this module trains the same points for the same trials: their records alone, once
_ALONE: dict[str, TrialRecords] = {}


def _assert_records_as_alone(sweep: Path, out: Path) -> None:
    """Every point's records equal ``train`` on its config alone, bitwise."""
    for point in load_sweep(sweep).points:
        if point.name not in _ALONE:
            _ALONE[point.name] = train(point.config, progress=False).records
        alone = _ALONE[point.name]
        swept = TrialRecords.load_npz(out / point.name / "records.npz")
        assert alone.end_time.equal(swept.end_time) and alone.steps.equal(swept.steps), point.name
        assert alone.corrections.equal(swept.corrections), point.name


def _wait_for(predicate, proc: subprocess.Popen, seconds: float = 120) -> None:
    deadline = time.monotonic() + seconds
    while not predicate():
        assert proc.poll() is None, proc.communicate()[1]
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.1)


def _results(out: Path) -> dict[str, dict]:
    return {n: json.loads((out / n / "result.json").read_text()) for n in NAMES if (out / n / "result.json").exists()}


def test_on_nodes_that_stay_a_killed_driver_resumes_groups_spread_and_records_equal_a_run_alone(tmp_path, sweep):
    cluster, _ = _cluster(workers=2)
    try:
        # a sweep through --address into a file:// URI, its driver killed with kill -9 after one point
        out = tmp_path / "out"
        cmd = _command(sweep, out, cluster.address)
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        _wait_for(lambda: bool(_results(out)), proc)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        done = _results(out)
        assert 1 <= len(done) < len(NAMES), "the sweep finished before it could be killed"
        ckpts = [out / n / "checkpoint.pt" for n in NAMES if n not in done and (out / n / "checkpoint.pt").exists()]
        time.sleep(2.0)
        stamps = [c.stat().st_mtime_ns for c in ckpts]
        time.sleep(1.5)
        assert [c.stat().st_mtime_ns for c in ckpts] == stamps  # the cluster ends a dead driver's tasks
        kept = {n: (out / n / "records.npz").read_bytes() for n in done}
        # --resume finishes it: the finished points' files as they were, the rest from their checkpoints
        res = subprocess.run(cmd + ["--resume"], capture_output=True, text=True, timeout=240)
        assert res.returncode == 0, res.stderr
        rows = json.loads(res.stdout)
        assert [r["point"] for r in rows] == NAMES and all(r["violations"] == 0 for r in rows)
        assert all((out / n / "records.npz").read_bytes() == kept[n] for n in done)
        # the groups went to both worker nodes (the head has no CPU), none was lost
        nodes = {r["node"] for r in rows}
        assert len(nodes) == 2 and "" not in nodes and all(r["attempt"] == 1 for r in rows), rows
        # the URI received every file, checkpoints included (pushed by the tasks themselves), each whole
        assert all((out / n / f).is_file() for n in NAMES for f in ("records.npz", "result.json", "checkpoint.pt"))
        assert (out / "summary.csv").is_file() and (out / "sweep.json").is_file()
        assert not list(out.rglob("*.partial"))
        _assert_records_as_alone(sweep, out)
    finally:
        cluster.shutdown()


def test_a_lost_node_s_group_resumes_elsewhere_and_no_node_left_is_one_error_that_resume_mends(tmp_path, sweep):
    cluster, nodes = _cluster(workers=2)
    try:
        # one of two nodes removed while both train: its group resumes on the other from its checkpoint
        out = tmp_path / "out"
        proc = subprocess.Popen(_command(sweep, out, cluster.address), stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        # (while both have checkpointed and neither has finished: node 0's group is then mid-way)
        _wait_for(lambda: sum((out / n / "checkpoint.pt").exists() for n in NAMES) >= 2 and not _results(out), proc)
        cluster.remove_node(nodes[0])
        stdout, stderr = proc.communicate(timeout=240)
        assert proc.returncode == 0, stderr
        rows = {r["point"]: r for r in json.loads(stdout)}
        retried = [r for r in rows.values() if r["attempt"] > 1]
        assert len(retried) == 1, rows  # the group of the lost node, started again ...
        assert retried[0]["resumed_from"] >= 1  # ... from its checkpoint, not from scratch
        assert retried[0]["node"] == nodes[1].node_id
        assert "its node or process was lost; attempt 2 resumed from its checkpoint" in stderr
        _assert_records_as_alone(sweep, out)

        # the last node removed: one line naming what is unfinished, exit 1; a new node and --resume finish
        out = tmp_path / "stranded"
        cmd = _command(sweep, out, cluster.address, "--node-wait", "2")
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        _wait_for(lambda: bool(_results(out)), proc)
        cluster.remove_node(nodes[1])
        _, stderr = proc.communicate(timeout=120)
        assert proc.returncode == 1
        error = [line for line in stderr.splitlines() if line.startswith("safe-rl: error:")]
        assert len(error) == 1 and "no live node" in error[0] and "--resume" in error[0], stderr
        assert "Traceback" not in stderr
        done = _results(out)
        unfinished = [n for n in NAMES if n not in done]
        assert done and all(n in error[0] for n in unfinished) and not any(n in error[0] for n in done)
        kept = {n: (out / n / "records.npz").read_bytes() for n in done}
        cluster.add_node(num_cpus=1)
        cluster.wait_for_nodes()
        res = subprocess.run(cmd + ["--resume"], capture_output=True, text=True, timeout=240)
        assert res.returncode == 0, res.stderr
        assert all((out / n / "records.npz").read_bytes() == kept[n] for n in done)
        _assert_records_as_alone(sweep, out)
    finally:
        cluster.shutdown()
