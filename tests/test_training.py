"""The training loop, configs, checkpoints and resuming."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from safe_rl.training import ConfigError, ExperimentConfig, load_experiment, load_suite, train
from safe_rl.training.agents import schedule
from safe_rl.training.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from safe_rl.modules import LaneGenerators
from safe_rl.training.loop import fingerprint

ROOT = Path(__file__).resolve().parents[1]


def small(algorithm: str, **kw) -> ExperimentConfig:
    cfg = ExperimentConfig(name=f"t-{algorithm}", algorithm=algorithm, runs=3, trials=4, seed=11,
                           checkpoint_every=1, **kw)
    cfg.integrator = dataclasses.replace(cfg.integrator, method="rk4", compile=False, native=True)  # the C interval
    return cfg


def test_schedule_is_linear_and_greedy_at_the_last_trial():
    s = schedule(0.225, 0.0, torch.arange(1000), 1000)
    assert s[0].item() == pytest.approx(0.225) and s[-1].item() == 0.0
    assert s[500].item() == pytest.approx(0.225 * (1 - 500 / 999))


@pytest.mark.parametrize("algorithm", ["sarsa", "cacla"])
def test_training_records_every_trial_without_violations(algorithm):
    result = train(small(algorithm), progress=False)
    r = result.records
    assert not torch.isnan(r.end_time).any() and not r.truncated.any()
    assert (r.violations == 0).all()
    assert (r.steps == torch.ceil(r.end_time / 0.25).long()).all()
    assert torch.allclose(r.ret, -r.steps.double())
    assert (r.mean_w > 0).all() and (r.mean_w <= 0.45).all()
    w_last = r.last_trial_w[0]
    assert int((~torch.isnan(w_last)).sum()) == int(r.steps[0, -1])


@pytest.mark.parametrize("algorithm", ["sarsa", "cacla"])
def test_same_seed_same_result_and_resume_is_exact(algorithm, tmp_path):
    cfg = small(algorithm)
    full = train(cfg, progress=False)
    again = train(cfg, progress=False)
    assert torch.equal(full.records.end_time, again.records.end_time)
    ckpt = tmp_path / "c.pt"
    part = train(cfg, checkpoint=ckpt, progress=False, max_env_steps=full.env_steps // 2)
    assert part.env_steps < full.env_steps
    resumed = train(cfg, checkpoint=ckpt, resume=True, progress=False)
    for name, value in full.records.as_dict().items():
        assert torch.equal(value.nan_to_num(-1), getattr(resumed.records, name).nan_to_num(-1)), name


@pytest.mark.parametrize("algorithm", ["sarsa", "cacla"])
def test_the_loop_equals_torchrl_env_step_and_the_loss_module(algorithm):
    """Each step of the loop replayed through TorchRL: ``env.step`` on the same state and
    action gives the same next state, and the loss module's ``sgd_step`` on that transition
    gives the same weights."""
    from tensordict import TensorDict

    from safe_rl.training.loop import _Run

    # the double integrator: short trials, so many resets (and actions after them) in few steps
    cfg = ExperimentConfig(name=f"t-{algorithm}", algorithm=algorithm, system="double_integrator", runs=3,
                           trials=10, seed=5, checkpoint_every=100, gamma=0.9)
    cfg.sarsa.values = [0.2, 0.8]
    cfg.rbf.centers = [9, 9]
    cfg.integrator = dataclasses.replace(cfg.integrator, method="rk4", substeps=4, chunk=4, compile=False, native=False)
    run, twin = _Run(cfg, "cpu"), _Run(cfg, "cpu")  # twin: the same weights, updated by sgd_step
    resets = 0
    for _ in range(150):
        before = run.lanes
        td = TensorDict({"observation": before.x, "time": before.t, "action": before.action}, batch_size=[3])
        nxt = run.env.step(td.clone())["next"]
        run.step()
        for key in ("observation", "time"):  # (the loop's state after a reset is the start state)
            got = getattr(run.lanes, {"observation": "x", "time": "t"}[key])
            keep = ~nxt["done"].squeeze(-1)
            assert torch.equal(got[keep], nxt[key][keep]), key
        td["learn"] = (before.trial < cfg.trials).unsqueeze(-1)
        if algorithm == "sarsa":  # a' is the action the loop takes next (where no lane was reset)
            nxt["action"] = run.lanes.action
        td["next"] = nxt
        resets += int(nxt["done"].sum())
        rates = (cfg.sarsa.alpha,) if algorithm == "sarsa" else (cfg.cacla.alpha_critic, cfg.cacla.alpha_actor)
        if algorithm == "cacla" or not bool(nxt["done"].any()):
            twin.agent.loss.sgd_step(td, *rates)
            for name, net in run.agent.networks.items():
                assert torch.equal(net.weight, twin.agent.networks[name].weight), name
        else:  # a reset lane's next action is a fresh start, not SARSA's target a': resync the twin
            for name, net in run.agent.networks.items():
                twin.agent.networks[name].weight.data.copy_(net.weight)
    assert resets > 3


def test_checkpoint_errors_are_clear_and_overwrite_nothing(tmp_path):
    cfg = small("sarsa")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="not a readable"):
        train(cfg, checkpoint=bad, resume=True, progress=False)
    assert bad.read_bytes() == b"not a checkpoint"
    foreign = tmp_path / "foreign.pt"
    torch.save({"something": torch.zeros(2)}, foreign)
    with pytest.raises(CheckpointError, match="not a safe_rl checkpoint"):
        load_checkpoint(foreign, fingerprint(cfg))
    other = tmp_path / "other.pt"
    save_checkpoint(other, {"fingerprint": "0000"})
    with pytest.raises(CheckpointError, match="different experiment"):
        train(cfg, checkpoint=other, resume=True, progress=False)


def test_checkpoints_cannot_run_code(tmp_path):
    class Evil:
        def __reduce__(self):
            return (os.system, ("echo pwned > " + str(tmp_path / "pwned"),))

    path = tmp_path / "evil.pt"
    torch.save({"format": "safe_rl.checkpoint/1", "x": Evil()}, path)
    with pytest.raises(CheckpointError):
        load_checkpoint(path, "any")
    assert not (tmp_path / "pwned").exists()


def test_shipped_configs_load():
    suite, exps = load_suite(ROOT / "configs" / "table1.yaml")
    assert [e.name for e in exps] == ["sarsa1", "sarsa2", "sarsa3", "sarsa4", "cacla"]
    assert [e.sarsa.values for e in exps[:4]] == [[0.1, 1.0], [0.1, 0.5], [0.5, 1.0], [0.9, 1.0]]
    assert all(e.runs == 20 and e.trials == 1000 and e.gamma == 0.5 for e in exps)
    assert exps[4].cacla.alpha_critic == 0.3 and exps[4].cacla.alpha_actor == 0.1
    assert [e.paper_end_time for e in exps] == [37.99, 66.78, 20.88, 21.41, 20.50]


@pytest.mark.parametrize("text, needle", [
    ("name: x\nalgorithm: sarsa\nlearning_rate: 0.3\n", "unknown key 'learning_rate'"),
    ("name: x\nsarsa:\n  alpah: 0.3\n", "unknown key 'sarsa.alpah'"),
    ("name: x\nruns: twenty\n", "runs: expected an integer"),
    ("name: x\ngamma: 1.5\n", "gamma must lie in [0, 1]"),
    ("name: x\nalgorithm: ppo\n", "algorithm: expected one of"),
    ("name: x\nsarsa:\n  values: [0.1, -1]\n", "sarsa.values"),
    ("name: x\nintegrator:\n  method: euler\n", "integrator.method"),
    ("name: x\nintegrator:\n  method: dopri5\n  rtol: 1.0e-2\n", "integrator.rtol must lie in"),
    ("name: x\nintegrator:\n  lyapunov_slack: -1.0e-5\n", "integrator.lyapunov_slack"),
    ("- just\n- a list\n", "mapping at the top level"),
    ("name: [unclosed\n", "not valid YAML"),
])
def test_config_errors_name_the_key_and_the_file(tmp_path, text, needle):
    path = tmp_path / "exp.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_experiment(path)
    assert needle in str(err.value) and str(path) in str(err.value)


def test_cli_config_error_is_one_line_exit_2(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("name: x\nalgorithm: sarsa\nrunz: 3\n")
    out = subprocess.run([sys.executable, "-m", "safe_rl.cli", "train", str(path)], capture_output=True, text=True)
    assert out.returncode == 2
    assert out.stderr.strip().count("\n") == 0 and "runz" in out.stderr and str(path) in out.stderr
    assert "Traceback" not in out.stderr


@pytest.mark.long  # (tens of seconds: the long checks, which CI runs too)
def test_kill_9_then_resume_gives_the_uninterrupted_result(tmp_path):
    cfg_path = tmp_path / "exp.yaml"
    # (long enough that a kill soon after its first checkpoint finds it running on a fast machine)
    cfg_path.write_text("name: k9\nalgorithm: sarsa\nruns: 2\ntrials: 120\nseed: 4\ncheckpoint_every: 2\n"
                        "integrator:\n  method: rk4\n  native: true\n  compile: false\n")
    cmd = [sys.executable, "-m", "safe_rl.cli", "train", str(cfg_path), "--no-progress", "--json"]
    ref = subprocess.run(cmd + ["--out", str(tmp_path / "ref")], capture_output=True, text=True, timeout=300)
    assert ref.returncode == 0, ref.stderr
    out = tmp_path / "killed"
    proc = subprocess.Popen(cmd + ["--out", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ckpt = out / "k9" / "checkpoint.pt"
    deadline = time.time() + 240
    while not ckpt.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.2)
    time.sleep(0.3)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert ckpt.exists()
    assert not (out / "k9" / "records.npz").exists(), "the run finished before it could be killed"
    res = subprocess.run(cmd + ["--out", str(out), "--resume"], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    from safe_rl.training.records import TrialRecords

    a = TrialRecords.load_npz(tmp_path / "ref" / "k9" / "records.npz")
    b = TrialRecords.load_npz(out / "k9" / "records.npz")
    for name, value in a.as_dict().items():
        assert torch.equal(value.nan_to_num(-1), getattr(b, name).nan_to_num(-1)), name


def _checkpointed(tmp_path):
    cfg = small("sarsa")
    ckpt = tmp_path / "c.pt"
    train(cfg, checkpoint=ckpt, progress=False, max_env_steps=30)
    return cfg, ckpt


@pytest.mark.parametrize("alteration,needle", [
    (lambda p: p["trial"].fill_(99), "trial counters leave"),
    (lambda p: p["trial"].__setitem__(0, -1), "trial counters leave"),
    (lambda p: p.__setitem__("trial", p["trial"][:2]), "trial counters are not"),
    (lambda p: p.pop("acc"), "lacks"),
    (lambda p: p["records"].__setitem__("end_time", p["records"]["end_time"][:, :2]), "records.end_time"),
    (lambda p: p["records"].__setitem__("steps", p["records"]["steps"].double()), "records.steps"),
    (lambda p: next(iter(p["networks"].values()))["weight"].fill_(float("nan")), "weights are not finite"),
    (lambda p: p.__setitem__("generator", torch.zeros(3, dtype=torch.uint8)), "does not fit"),
    (lambda p: p.__setitem__("env_steps", -5), "step count"),
])
def test_a_checkpoint_with_altered_content_is_refused(tmp_path, alteration, needle):
    """Altered and re-digested (what a careless edit or a bug would write): the schema refuses it."""
    from safe_rl.training.checkpoint import content_digest

    cfg, ckpt = _checkpointed(tmp_path)
    data = torch.load(ckpt, weights_only=True)
    alteration(data["payload"])
    data["digest"] = content_digest(data["payload"])
    torch.save(data, ckpt)
    with pytest.raises(CheckpointError, match=needle):
        train(cfg, checkpoint=ckpt, resume=True, progress=False)


def test_byte_flips_in_a_checkpoint_are_refused_or_harmless(tmp_path):
    """Every single-byte flip either fails to load with a clear error or leaves the content intact."""
    from safe_rl.training.checkpoint import content_digest

    cfg, ckpt = _checkpointed(tmp_path)
    good = ckpt.read_bytes()
    original = content_digest(load_checkpoint(ckpt, fingerprint(cfg)))
    gen = torch.Generator().manual_seed(0)
    refused = harmless = 0
    for pos in torch.randint(0, len(good), (150,), generator=gen).tolist():
        flipped = bytearray(good)
        flipped[pos] ^= 0xFF
        ckpt.write_bytes(bytes(flipped))
        try:
            payload = load_checkpoint(ckpt, fingerprint(cfg))
        except CheckpointError:
            refused += 1
            continue
        assert content_digest(payload) == original, f"byte {pos} changed the state silently"
        harmless += 1
    assert refused > 100 and refused + harmless == 150


@pytest.mark.parametrize("unwritten", [3, 256])
def test_records_written_in_batches_equal_each_trial_and_its_logged_scalars(monkeypatch, unwritten):
    """The loop keeps the record rows of finished trials and writes them in batches: every
    batch size gives the same records, and the logger gets every trial's fields once, equal to them."""
    from safe_rl.training.loop import _Run

    class Scalars:
        def __init__(self):
            self.seen: dict[tuple[str, int], float] = {}

        def log_scalar(self, name, value, step=None):
            assert (name, step) not in self.seen
            self.seen[(name, step)] = value

    monkeypatch.setattr(_Run, "UNWRITTEN_STEPS", unwritten)
    cfg = small("sarsa")
    cfg.trials = 6
    logger = Scalars()
    rec = train(cfg, progress=False, logger=logger).records
    monkeypatch.setattr(_Run, "UNWRITTEN_STEPS", 1)
    ref = train(cfg, progress=False).records
    for name, value in ref.as_dict().items():
        assert torch.equal(value.nan_to_num(-1), getattr(rec, name).nan_to_num(-1)), name
    assert len(logger.seen) == 3 * 6 * 6
    for (name, step), value in logger.seen.items():
        run, field = name.split("/")
        stored = float(getattr(rec, field)[int(run[3:]), step - 1])
        assert value == stored or (value != value and stored != stored), (name, step)


def test_a_compiled_step_is_never_shared_by_two_layouts_of_blocks():
    """The random numbers are laid out block by block inside the graph: the same lane count split
    into other blocks gets its own compiled step (the key names the blocks)."""
    from safe_rl.training.agents import build_agent
    from safe_rl.training.loop import make_training_env
    from safe_rl.training.step import TrainingStep

    a, b = small("sarsa"), small("sarsa")
    a.name, b.name, a.runs, b.runs = "a", "b", 1, 2
    one = dataclasses.replace(small("sarsa"), name="ab")
    steps = []
    for blocks, sizes in (([one], [3]), ([a, b], [1, 2])):
        env = make_training_env(blocks, "cpu")
        gens = LaneGenerators([torch.Generator().manual_seed(i) for i in range(len(sizes))], sizes)
        agent = build_agent(dataclasses.replace(one, runs=3), env.base_env.system, gens, "cpu")
        steps.append(TrainingStep(env, agent, 4, compile=True))
    assert steps[0].agent.block_sizes == [3] and steps[1].agent.block_sizes == [1, 2]
    assert steps[0]._fn.func is not steps[1]._fn.func
