"""Checkpoints checked for meaning: an edit with its digest recomputed is refused, naming the entry.

A digest detects damage, not a deliberate editor: these tests edit a real checkpoint, recompute
its digest exactly as an editor would (``content_digest``), and expect one ``CheckpointError``
line naming what was edited, with the file left as it was. Unedited checkpoints, taken all
along a run, load, and the one taken mid-trial resumes to the uninterrupted run's records.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from safe_rl.cli import main
from safe_rl.modules import RandomStream
from safe_rl.training import load_experiment, train
from safe_rl.training.checkpoint import (NORMAL_DRAW_BOUND, CheckpointError, content_digest, load_checkpoint,
                                         weight_bounds)
from safe_rl.training.loop import _Run

ALGORITHMS = ("sarsa", "cacla")


class Trained:
    """A tiny experiment of one algorithm: its config file, the uninterrupted run's records, every
    checkpoint that run wrote (bytes), one of them taken with a lane mid-trial (``partial``), and
    a fresh run to load edited checkpoints into (a refused load changes nothing it later reads)."""

    def __init__(self, folder: Path, algorithm: str) -> None:
        self.config_path = folder / "exp.yaml"
        self.config_path.write_text(f"name: m-{algorithm}\nalgorithm: {algorithm}\nruns: 2\ntrials: 4\nseed: 7\n"
                                    "checkpoint_every: 1\nintegrator: {method: rk4, native: true, compile: false}\n")
        self.cfg = load_experiment(self.config_path)
        whole = folder / "whole.pt"
        self.snapshots: list[bytes] = []

        def keep(done, total):  # (called before the loop writes the checkpoint of this trial change)
            if whole.exists():
                self.snapshots.append(whole.read_bytes())

        self.full = train(self.cfg, checkpoint=whole, progress=keep)
        self.snapshots.append(whole.read_bytes())  # the final one: every run finished
        self.partial = folder / "partial.pt"
        middle = self.snapshots[len(self.snapshots) // 2 - 1: len(self.snapshots) // 2 + 1]
        self.partial.write_bytes(max(middle, key=lambda b: float(_payload(b)["acc"]["steps"].max())))
        self.payload = torch.load(self.partial, weights_only=True)["payload"]
        assert float(self.payload["acc"]["steps"].max()) > 0  # (a lane mid-trial: some edits below need one)
        assert 0 < int(self.payload["trial"].min()) and int(self.payload["trial"].max()) < self.cfg.trials - 1
        self.loader = _Run(self.cfg, "cpu")


def _payload(data: bytes) -> dict:
    import io

    return torch.load(io.BytesIO(data), weights_only=True)["payload"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> dict[str, Trained]:
    return {a: Trained(tmp_path_factory.mktemp(a), a) for a in ALGORITHMS}


def _edited(source: Path, target: Path, edit) -> Path:
    """``source`` with ``edit`` applied to its payload and the digest recomputed, as an editor would."""
    data = torch.load(source, weights_only=True)
    edit(data["payload"])
    data["digest"] = content_digest(data["payload"])
    torch.save(data, target)
    return target


def _busiest(p) -> int:
    """The lane with the most decisions in its trial in progress."""
    return int(p["acc"]["steps"].argmax())


def _weights(p) -> dict:
    return next(iter(p["networks"].values()))


def _reset_look(p) -> None:
    """The busiest lane's totals, time and last-trial record as if it had just been reset, its
    state left mid-trial."""
    i = _busiest(p)
    for v in p["acc"].values():
        v[i] = 0.0
    p["lanes"]["t"][i] = 0.0
    p["records"]["last_trial_w"][i] = float("nan")


def _in_last_trial_w(p) -> None:
    w = p["records"]["last_trial_w"]
    w[0, 0] = 5.0 if not torch.isnan(w[0, 0]) else 0.3  # out of range, or written where nothing was


#: (name, edit of the payload, what the refusal names); both algorithms
EDITS = [
    ("theta_dot 1e60", lambda p: p["lanes"]["x"].__setitem__((0, 1), 1e60), "lanes.x"),
    ("state NaN", lambda p: p["lanes"]["x"].__setitem__((1, 0), float("nan")), "lanes.x"),
    ("angle unwrapped", lambda p: p["lanes"]["x"].__setitem__((0, 0), p["lanes"]["x"][0, 0] + 2 * math.pi), "lanes.x"),
    ("mid-trial state at a reset", _reset_look, "lanes.x"),
    ("t = -1e9", lambda p: p["lanes"]["t"].__setitem__(0, -1e9), "lanes.t"),
    ("t = inf", lambda p: p["lanes"]["t"].__setitem__(0, float("inf")), "lanes.t"),
    ("t off the decision grid", lambda p: p["lanes"]["t"].__setitem__(_busiest(p), p["lanes"]["t"][_busiest(p)] + 0.1),
     "lanes.t"),
    ("phi doubled", lambda p: p["lanes"]["phi"].mul_(2), "lanes.phi"),
    ("total NaN", lambda p: p["acc"]["ret"].__setitem__(0, float("nan")), "acc.ret"),
    ("total 1e300", lambda p: p["acc"]["ret"].__setitem__(0, 1e300), "acc.ret"),
    ("steps 1e300", lambda p: p["acc"]["steps"].__setitem__(0, 1e300), "acc.steps"),
    ("violations halved", lambda p: p["acc"]["violations"].__setitem__(0, 0.5), "acc.violations"),
    ("corrections beyond steps", lambda p: p["acc"]["corrections"].__setitem__(0, p["acc"]["steps"][0] + 1),
     "acc.corrections"),
    ("w_sum 1e6", lambda p: p["acc"]["w_sum"].__setitem__(_busiest(p), 1e6), "acc.w_sum"),
    ("weights x 1000", lambda p: [n["weight"].mul_(1000) for n in p["networks"].values()], "weight reaches"),
    ("grid moved", lambda p: _weights(p)["centers_0"].add_(0.1), "centers_0"),
    ("runs marked finished", lambda p: p["trial"].fill_(4), "records.steps"),
    ("a counter lowered", lambda p: p["trial"].__setitem__(int(p["trial"].argmax()), p["trial"].max() - 1),
     "records."),
    ("a record's return", lambda p: p["records"]["ret"].__setitem__((0, 0), -1.0), "records.ret"),
    ("a record's end time", lambda p: p["records"]["end_time"].__setitem__((0, 0), 1e9), "records.end_time"),
    ("a record's violations", lambda p: p["records"]["violations"].__setitem__((0, 0), 10**6), "records.violations"),
    ("last trial's w", _in_last_trial_w, "records.last_trial_w"),
    ("env_steps + 1", lambda p: p.__setitem__("env_steps", p["env_steps"] + 1), "env_steps"),
    ("next_checkpoint far", lambda p: p.__setitem__("next_checkpoint", 10**6), "next_checkpoint"),
    ("generator zeroed", lambda p: p["generator"][0]["generator"].zero_(), "generator"),
    ("generator cut", lambda p: p["generator"][0].__setitem__("generator", p["generator"][0]["generator"][:-8]),
     "generator"),
    ("generator 2-D", lambda p: p["generator"][0].__setitem__("generator", p["generator"][0]["generator"].view(2, -1)),
     "generator"),
    ("generator not a list", lambda p: p.__setitem__("generator", {"seed": 3}), "generator"),
    ("pending NaN", lambda p: p["generator"][0].__setitem__("pending", torch.full((5,), float("nan"),
                                                                                  dtype=torch.float64)), "generator"),
    ("pending float32", lambda p: p["generator"][0].__setitem__("pending", torch.full((5,), 0.5)), "generator"),
    ("pending 2-D", lambda p: p["generator"][0].__setitem__("pending", torch.zeros(2, 2, dtype=torch.float64)),
     "generator"),
    ("pending too many", lambda p: p["generator"][0].__setitem__("pending", torch.zeros(10**5, dtype=torch.float64)),
     "generator"),
    ("an entry no run writes", lambda p: p.__setitem__("extra", 1), "entries no run writes"),
]

#: edits of the action, by algorithm
ACTION_EDITS = {
    "cacla": [("action inf", lambda p: p["lanes"]["action"].__setitem__((0, 0), float("inf"))),
              ("action 1e6", lambda p: p["lanes"]["action"].__setitem__((0, 0), 1e6)),
              ("action NaN", lambda p: p["lanes"]["action"].__setitem__((1, 0), float("nan")))],
    "sarsa": [("index 2 of 2 values", lambda p: p["lanes"]["action"].__setitem__(0, 2)),
              ("index -1", lambda p: p["lanes"]["action"].__setitem__(1, -1))],
}

CASES = ([(a, name, edit, needle) for a in ALGORITHMS for name, edit, needle in EDITS]
         + [(a, name, edit, "lanes.action") for a, edits in ACTION_EDITS.items() for name, edit in edits])


@pytest.mark.parametrize("algorithm,name,edit,needle", CASES, ids=[f"{c[0]}: {c[1]}" for c in CASES])
def test_an_edit_with_its_digest_recomputed_is_refused_naming_the_entry(trained, tmp_path, algorithm, name, edit,
                                                                         needle):
    run = trained[algorithm]
    path = _edited(run.partial, tmp_path / "edited.pt", edit)
    with pytest.raises(CheckpointError, match=r"checkpoint") as err:
        run.loader.load(load_checkpoint(path, run.loader.fingerprint))  # what train(resume=True) does first
    message = str(err.value)
    assert needle in message and "\n" not in message, message


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_a_refused_resume_writes_nothing(trained, tmp_path, algorithm):
    run = trained[algorithm]
    path = _edited(run.partial, tmp_path / "edited.pt", lambda p: p["acc"]["ret"].__setitem__(0, 1e300))
    before = path.read_bytes()
    with pytest.raises(CheckpointError, match=r"acc\.ret"):
        train(run.cfg, checkpoint=path, resume=True, progress=False)
    assert path.read_bytes() == before


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_every_checkpoint_of_a_real_run_loads_and_the_mid_trial_one_resumes_exactly(trained, tmp_path, algorithm):
    run = trained[algorithm]
    assert len(run.snapshots) >= 4  # one per trial change of the slowest lane, and the final one
    path = tmp_path / "snap.pt"
    for data in run.snapshots:
        path.write_bytes(data)
        loaded = _Run(run.cfg, "cpu")
        loaded.load(load_checkpoint(path, loaded.fingerprint))  # no refusal
    assert loaded.all_done  # (the final checkpoint: every run finished)
    resumed = train(run.cfg, checkpoint=_copy(run.partial, tmp_path / "p.pt"), resume=True, progress=False)
    for field, value in run.full.records.as_dict().items():
        assert torch.equal(value.nan_to_num(-1), getattr(resumed.records, field).nan_to_num(-1)), field


def _copy(source: Path, target: Path) -> Path:
    target.write_bytes(source.read_bytes())
    return target


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_the_weight_bound_is_far_above_real_weights_and_below_a_thousandfold(trained, algorithm):
    """The bound is a generous sanity bound: real weights lie well inside it, ×1000 well outside."""
    run = trained[algorithm]
    built = _Run(run.cfg, "cpu")
    bounds = weight_bounds(built.agent, built.system, built.env.base_env.max_steps)
    for name, state in run.payload["networks"].items():
        largest = float(state["weight"].abs().max())
        assert 0 < 10 * largest < bounds[name] < 1000 * largest, (name, largest, bounds[name])


def test_the_normal_draw_bound_covers_torch_normals():
    """The bound on an exploration draw holds for many of torch's normals (they stay below ~8.6)."""
    xi = torch.randn(1_000_000, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    assert float(xi.abs().max()) < 9 < NORMAL_DRAW_BOUND < 40


def test_cli_resume_of_an_edited_checkpoint_exits_2_in_one_line_and_overwrites_nothing(trained, tmp_path, capsys):
    run = trained["cacla"]
    folder = tmp_path / "runs" / run.cfg.name
    folder.mkdir(parents=True)
    ckpt = _edited(run.partial, folder / "checkpoint.pt", lambda p: p["lanes"]["x"].__setitem__((0, 1), 1e60))
    records = folder / "records.npz"
    records.write_bytes(b"an earlier run's records")
    before = ckpt.read_bytes()
    capsys.readouterr()
    assert main(["train", str(run.config_path), "--out", str(tmp_path / "runs"), "--resume", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "lanes.x" in err and "certified set" in err, err
    assert ckpt.read_bytes() == before and records.read_bytes() == b"an earlier run's records"


def test_a_refused_stream_state_leaves_the_stream_as_it_was():
    stream = RandomStream(torch.Generator().manual_seed(5))
    stream.uniform(10, dtype=torch.float64)
    stream.use(3)
    state = stream.get_state()
    expected = RandomStream(torch.Generator().manual_seed(5))
    expected.set_state(state)
    for bad in ({"generator": torch.zeros_like(state["generator"]), "pending": state["pending"]},
                {"generator": state["generator"], "pending": torch.tensor([0.5, 1.0], dtype=torch.float64)},
                {"generator": state["generator"].double(), "pending": state["pending"]}):
        with pytest.raises(ValueError, match="random stream's state"):
            stream.set_state(bad)
    assert torch.equal(stream.rand((20,), dtype=torch.float64), expected.rand((20,), dtype=torch.float64))


@pytest.mark.slow
@pytest.mark.parametrize("config,compiled", [pytest.param("cacla", True, marks=pytest.mark.long),
                                             ("double_integrator", False),
                                             pytest.param("cart_pole", False, marks=pytest.mark.long)])
def test_checkpoints_of_other_systems_and_of_a_compiled_step_load(tmp_path, config, compiled):
    """No refusal where the numbers come from a compiled graph (the action and features within
    rounding of the eager ones) or from another system (its certified set, its decision interval)."""
    import dataclasses

    cfg = load_experiment(Path(__file__).resolve().parents[1] / "configs" / f"{config}.yaml").quick(trials=3)
    cfg = dataclasses.replace(cfg, checkpoint_every=1, compile=compiled)
    whole = tmp_path / "c.pt"
    snapshots: list[bytes] = []
    train(cfg, checkpoint=whole, progress=lambda done, total: whole.exists() and snapshots.append(whole.read_bytes()))
    snapshots.append(whole.read_bytes())
    for data in snapshots:
        whole.write_bytes(data)
        loaded = _Run(cfg, "cpu")
        loaded.load(load_checkpoint(whole, loaded.fingerprint))
