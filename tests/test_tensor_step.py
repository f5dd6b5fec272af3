"""The training step's layers held to TorchRL's contract, and the compiled step to the eager one.

``ConstrainedStep`` composes the env's and the transforms' tensor methods; for the same input
it must give exactly what ``env.step`` gives (and a partial reset what ``env.reset`` with
``_reset`` gives). The compiled training step is ``torch.compile`` of the same function: its
records must equal the eager step's to rounding.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch
from torchrl.envs import StepCounter
from torchrl.envs.utils import check_env_specs

from safe_rl import make_env
from safe_rl.envs.tensor_step import ConstrainedStep
from safe_rl.integration.integrator import IntegratorConfig
from safe_rl.training import ExperimentConfig, train
from safe_rl.training.step import TrainingStep

NATIVE = IntegratorConfig(method="rk4", native=True)


def _actions(kind: str, n: int, gen: torch.Generator) -> torch.Tensor:
    if kind != "continuous":  # includes out-of-range indices (mapped to NaN, then the fallback)
        return torch.randint(-1, 4, (n,), generator=gen)
    a = torch.rand(n, 1, generator=gen, dtype=torch.float64) * 0.6 - 0.1
    a[0], a[1], a[2] = float("nan"), float("inf"), -1.0  # corrected, never passed on
    return a


@pytest.mark.parametrize("kind", ["continuous", "discrete", "per-lane table"])
def test_constrained_step_and_reset_equal_torchrl(kind):
    n = 6
    values = None
    if kind == "discrete":
        values = [0.0225, 0.1125, 0.225]
    elif kind == "per-lane table":
        values = torch.linspace(0.02, 0.4, n * 3, dtype=torch.float64).reshape(n, 3)
    env = make_env("pendulum", num_envs=n, integrator=NATIVE, discrete_values=values)
    check_env_specs(env)
    step = ConstrainedStep(env)
    gen = torch.Generator().manual_seed(3)
    root = env.reset()
    for i in range(40):
        root.set("action", _actions(kind, n, gen))
        ours = step(root["observation"], root["time"], root["action"])
        theirs = env.step(root.clone(False))["next"]
        assert set(ours) == set(theirs.keys()) - {"step_count"}
        for key, value in ours.items():
            assert value.dtype == theirs[key].dtype and torch.equal(value.nan_to_num(-7), theirs[key].nan_to_num(-7)), key
        done = torch.rand(n, generator=gen) < 0.3  # partial resets of random lanes
        if i % 7 == 3:
            done[:] = True
        nxt = theirs.exclude("reward", "done", "terminated", "truncated")
        if done.any():
            x, t = step.reset(done, nxt["observation"], nxt["time"])
            root = env.reset(nxt.set("_reset", done.unsqueeze(-1)))
            assert torch.equal(x, root["observation"]) and torch.equal(t, root["time"])
        else:
            root = nxt


def test_other_stacks_are_refused_with_a_clear_error():
    for env in (make_env("pendulum", num_envs=2, action="torque", safety_filter=0.5),
                make_env("pendulum", num_envs=2).base_env):
        with pytest.raises(ValueError, match="ConstrainedStep needs"):
            ConstrainedStep(env)
    env = make_env("pendulum", num_envs=2)
    env.append_transform(StepCounter())
    with pytest.raises(ValueError, match="ConstrainedStep needs"):
        ConstrainedStep(env)


def _cfg(algorithm: str, system: str = "pendulum") -> ExperimentConfig:
    method = "dopri5" if system.endswith("-dopri5") else "rk4"
    system = system.removesuffix("-dopri5")
    cfg = ExperimentConfig(name=f"c-{algorithm}", algorithm=algorithm, system=system, runs=3, trials=6, seed=4)
    if system == "pendulum":  # the native RK4 or Dormand-Prince: one custom-operator node of the graph
        cfg.integrator = IntegratorConfig(method=method, native=True)
    else:  # a system written only in torch: its RK4 interval runs between the step's two graphs,
        cfg.rbf.centers = [9, 9]  # its compiled Dormand–Prince interval is traced into the one graph
        cfg.gamma = 0.9
        cfg.integrator = (IntegratorConfig(method="dopri5", compile=True) if method == "dopri5"
                          else IntegratorConfig(method="rk4", substeps=4, chunk=4))
    return cfg


@pytest.mark.slow
@pytest.mark.parametrize("algorithm, system", [pytest.param("sarsa", "pendulum", marks=pytest.mark.long),
                                               ("cacla", "pendulum"),
                                               pytest.param("cacla", "pendulum-dopri5", marks=pytest.mark.long),
                                               pytest.param("cacla", "double_integrator", marks=pytest.mark.long),
                                               ("sarsa", "double_integrator-dopri5"),
                                               pytest.param("cacla", "double_integrator-dopri5", marks=pytest.mark.long)])
def test_the_compiled_step_equals_the_eager_step(algorithm, system, tmp_path, caplog):
    cfg = _cfg(algorithm, system)
    with caplog.at_level("WARNING"):
        _same_records(train(cfg, progress=False).records,
                      train(dataclasses.replace(cfg, compile=True), progress=False).records)
    assert not caplog.records, caplog.text  # (the one graph compiled: no fallback to two graphs)
    if algorithm == "sarsa":  # another value table and seed reuse the graph: the table is an input, not baked in
        from safe_rl.training import step

        compiled = len(step._COMPILED)
        other = dataclasses.replace(cfg, seed=9)
        other.sarsa = dataclasses.replace(cfg.sarsa, values=[0.3, 0.8])
        compiled_other = train(dataclasses.replace(other, compile=True), progress=False)
        _same_records(train(other, progress=False).records, compiled_other.records)
        assert len(step._COMPILED) == compiled
        # interrupted and resumed from its checkpoint, the compiled run gives bitwise its records
        ckpt = tmp_path / "c.pt"
        train(dataclasses.replace(other, compile=True), checkpoint=ckpt, progress=False,
              max_env_steps=compiled_other.env_steps // 2)
        resumed = train(dataclasses.replace(other, compile=True), checkpoint=ckpt, resume=True, progress=False)
        for name, value in compiled_other.records.as_dict().items():
            assert torch.equal(value.nan_to_num(-1), getattr(resumed.records, name).nan_to_num(-1)), name


def _same_records(a, b) -> None:
    for name in ("steps", "violations", "corrections", "truncated"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    for name in ("ret", "mean_w"):
        assert torch.allclose(getattr(a, name), getattr(b, name), rtol=0, atol=1e-8, equal_nan=True), name
    # the compiled arithmetic differs from the eager one by rounding; where a trajectory grazes the
    # goal inside a step, rounding can decide which sample of the step brackets the entry, which
    # moves the located entry time by a small fraction of a substep (seen: 9.2e-6 s in one lane)
    assert torch.allclose(a.end_time, b.end_time, rtol=0, atol=1e-4, equal_nan=True), "end_time"
    assert int(a.violations.sum()) == 0 and not a.truncated.all()


def test_the_step_mode_is_decided_once_and_stated(caplog):
    from safe_rl.training.agents import build_agent
    from safe_rl.training.loop import make_training_env

    for method, native, compiled, graphs in (("rk4", True, False, "one graph"), ("dopri5", True, False, "one graph"),
                                             ("dopri5", False, False, "two graphs"),
                                             ("rk4", False, True, "two graphs"),
                                             ("dopri5", False, True, "one graph (compiled-dopri5 interval, traced")):
        cfg = _cfg("cacla")
        cfg.integrator = IntegratorConfig(method=method, native=native, compile=compiled)
        env = make_training_env(cfg, "cpu")
        agent = build_agent(cfg, env.base_env.system, torch.Generator().manual_seed(0), "cpu")
        caplog.clear()
        with caplog.at_level("INFO", logger="safe_rl.training.step"):
            step = TrainingStep(env, agent, cfg.trials, compile=True)
        assert step.mode == "compiled" and graphs in caplog.text, caplog.text
        assert TrainingStep(env, agent, cfg.trials).mode == "eager"


@pytest.mark.slow
def test_a_system_the_steps_graph_cannot_hold_whole_trains_as_two_graphs_with_a_warning(monkeypatch, caplog):
    """A graph break in a torch-only system's vector field cannot sit inside the traced interval's
    while_loop: the step says so once and runs as two graphs around the interval (which itself
    then runs eagerly, with its own warning), with the eager step's records."""
    from safe_rl.systems.double_integrator import DoubleIntegrator

    plain = DoubleIntegrator.closed_loop_prepared

    def with_a_graph_break(self, x, prepared):
        torch._dynamo.graph_break()
        return plain(self, x, prepared)

    monkeypatch.setattr(DoubleIntegrator, "closed_loop_prepared", with_a_graph_break)
    cfg = _cfg("cacla", "double_integrator-dopri5")
    cfg.trials = 3
    eager = train(cfg, progress=False).records
    caplog.clear()
    with caplog.at_level("WARNING"):
        compiled = train(dataclasses.replace(cfg, compile=True), progress=False).records
    warned = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert sum("with the torch dopri5 interval traced into it, could not be compiled" in m for m in warned) == 1, warned
    assert sum("interval could not be compiled" in m for m in warned) == 1, warned  # (the integrator's)
    _same_records(eager, compiled)
    caplog.clear()  # a later step of the same experiment (a rebuilt env, a resumed run) goes to two graphs at once
    with caplog.at_level("WARNING"):
        again = train(dataclasses.replace(cfg, compile=True), progress=False).records
    assert not [r for r in caplog.records if r.name == "safe_rl.training.step"], caplog.text
    _same_records(eager, again)


@pytest.mark.slow
def test_a_step_compiled_after_another_systems_keeps_its_values_static(caplog):
    """Dynamo remembers, per function, which floats and sizes changed between its compiles and
    makes them symbolic in the next (also after a finished block of lanes leaves the env); each
    step key's copy of the step has its own name, so another system's interval length or another
    lane count does not turn this step's into symbols (a symbolic float cannot enter the traced
    interval's while_loop: the step fell back to two graphs)."""
    first = _cfg("cacla")
    first.runs, first.trials = 2, 2
    train(dataclasses.replace(first, compile=True), progress=False)
    cfg = _cfg("sarsa", "double_integrator-dopri5")
    cfg.trials = 3
    with caplog.at_level("WARNING"):
        train(dataclasses.replace(cfg, compile=True), progress=False)
    assert not [r for r in caplog.records if r.name == "safe_rl.training.step"], caplog.text
