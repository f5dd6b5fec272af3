"""The transform contract, in the pattern TorchRL tests its own transforms, for every transform.

``LyapunovConstraint``, ``DiscreteParameter`` and ``CLFSafetyFilter`` on the pendulum, the double
integrator and the cart-pole: a single env, ``SerialEnv``/``ParallelEnv`` of transformed envs, the
transform on top of a batched env, ``clone()`` and ``deepcopy`` onto a second env (bitwise the
trajectory of a fresh transform), ``Compose``, insert/pop, no env, a replay buffer of collected
steps, ``check_env_specs``, and the adversarial actions of ``tests/test_adversarial.py``.

Each transform is tested in the stack it is used in: ``LyapunovConstraint`` alone,
``DiscreteParameter`` in front of it, ``CLFSafetyFilter`` behind it on a raw-torque env. What an
env integrates is checked against a reference ``CLFEnv`` built directly on the closed loop it
should integrate (the filtered one, :class:`CLFFilteredTorque`, or the raw one).
"""

from __future__ import annotations

import copy
import functools
import math
import multiprocessing

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import SamplerWithoutReplacement
from torchrl.envs import Compose, ParallelEnv, SerialEnv, StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs
from test_adversarial import ADVERSARIES, _actions, _level_set_states

import safe_rl
from safe_rl.envs import CLFEnv
from safe_rl.envs.tensor_step import ConstrainedStep
from safe_rl.integration.integrator import IntegratorConfig
from safe_rl.systems import make_system
from safe_rl.systems.torque_filter import CLFFilteredTorque, RawTorque
from safe_rl.transforms import FILTER_KEYS, CLFSafetyFilter, DiscreteParameter, LyapunovConstraint

SYSTEMS = ("pendulum", "double_integrator", "cart_pole")
KINDS = ("constraint", "discrete", "filter")
LANES = 3
#: ParallelEnv's workers: forked where the platform can (as TorchRL's tests start them), which
#: spares each worker the imports a spawned one repeats
START_METHOD = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
#: for the checks of structure (bitwise comparisons): cheap, not accurate
FAST = IntegratorConfig(method="rk4", substeps=4, chunk=4)


def _accurate(system: str, kind: str) -> IntegratorConfig:
    """The integrators the adversarial checks trust (as tests/test_adversarial.py runs them)."""
    if (system, kind) == ("cart_pole", "filter"):  # the blended filter is C¹: dopri5 resolves it
        return IntegratorConfig()
    return IntegratorConfig(method="rk4", substeps=40, chunk=40, native=system == "pendulum" and kind != "filter")


class Stack:
    """One transform under test on one system, in the stack it is used in."""

    def __init__(self, kind: str, system: str, integrator: IntegratorConfig = FAST, lanes: int = LANES) -> None:
        self.kind, self.integrator, self.lanes = kind, integrator, lanes
        self.inner = make_system(system)
        self.system = RawTorque(self.inner) if kind == "filter" else self.inner
        self.values = torch.linspace(self.system.param_low, self.system.param_high, 3, dtype=torch.float64).tolist()

    def base(self) -> CLFEnv:
        return CLFEnv(self.system, self.lanes, integrator=self.integrator)

    def transform(self):
        """A fresh transform under test."""
        if self.kind == "constraint":
            return LyapunovConstraint(self.system)
        if self.kind == "discrete":
            return DiscreteParameter(self.values)
        return CLFSafetyFilter(0.0)

    def others(self) -> list:
        """The rest of its stack (fresh)."""
        return [] if self.kind == "constraint" else [LyapunovConstraint(self.system)]

    def env(self) -> TransformedEnv:
        return TransformedEnv(self.base(), Compose(*self.others(), self.transform()))

    def filtered(self) -> CLFFilteredTorque:
        """The closed loop a filtered env must integrate, built independently of the transform."""
        return CLFFilteredTorque(self.inner, 0.0, 1.0, getattr(self.inner, "filter_band", 0.0))

    def actions(self, step: int, gen: torch.Generator, adversary: str | None = None) -> torch.Tensor:
        """The adversaries of tests/test_adversarial.py in turn (indices for the discrete transform:
        NaN, ±inf, huge, fractional and in-range ones alike)."""
        adversary = ADVERSARIES[step % len(ADVERSARIES)] if adversary is None else adversary
        low, high = (0, len(self.values) - 1) if self.kind == "discrete" else (self.system.param_low,
                                                                                self.system.param_high)
        return _actions(adversary, self.lanes, step, low, high, gen)


def _trajectory(env, stack: Stack, steps: int, seed: int = 0) -> TensorDict:
    gen = torch.Generator().manual_seed(seed)
    td = env.reset()
    rows = []
    for k in range(steps):
        td["action"] = stack.actions(k, gen)
        td, root = env.step_and_maybe_reset(td)
        rows.append(td.clone())
        td = root
    return torch.stack(rows)


def _same(a: TensorDict, b: TensorDict) -> None:
    """Bitwise equal, NaN included."""
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, equal_nan=True, msg=f"{key} differs")


def _assert_integrated(st: Stack, td: TensorDict, out: TensorDict, filtered: bool) -> None:
    """``out`` is the step from ``td`` under the filtered closed loop (``filtered``) or the raw one,
    and for the filter's stacks not under the other (the two differ there: the check can fail)."""
    applied = out["applied_param"] if "applied_param" in out.keys() else env_clamp(st, td["action"])
    loops = {True: st.filtered(), False: st.system} if st.kind == "filter" else {False: st.system}
    nxt = {f: CLFEnv(loop, st.lanes, integrator=st.integrator).step_tensors(td["observation"], td["time"], applied)
           for f, loop in loops.items()}
    assert torch.equal(out["observation"], nxt[filtered]["observation"]), f"filtered={filtered}"
    if st.kind == "filter":
        assert not torch.equal(out["observation"], nxt[not filtered]["observation"])
    assert ("filter_applied" in out.keys()) == filtered


def _level_set_start(env, st: Stack, gen: torch.Generator, k: int) -> TensorDict:
    """A reset tensordict moved to states of the start's level set, with actions of step ``k``: for
    the torque stacks the torque that raises ``L`` fastest (at the bound, beyond it, infinite), which
    the filter must change wherever ``L_g L ≠ 0`` and ``L > 0`` (outside the goal region, where
    ``L`` may not rise at all)."""
    td = env.reset()
    x = _level_set_states(env, 16 * st.lanes, gen)
    x = x[st.inner.lyapunov(x) > 0][: st.lanes]
    assert len(x) == st.lanes
    td["observation"] = x
    if st.kind != "filter":
        return td.set("action", st.actions(k, gen))
    magnitude = (st.system.param_high, 1e300, math.inf)[k % 3]
    return td.set("action", torch.sign(st.inner.lie_derivatives(x)[1]) * magnitude)


cases = pytest.mark.parametrize("system", SYSTEMS)
kinds = pytest.mark.parametrize("kind", KINDS)


# ---- single env, specs ---------------------------------------------------------------------------
@kinds
@cases
def test_single_env_specs_and_the_action_range(kind, system):
    st = Stack(kind, system)
    env = st.env()
    check_env_specs(env)
    spec = env.action_spec
    if kind == "discrete":
        assert isinstance(spec, Categorical) and spec.space.n == len(st.values)
    else:  # the range a policy should aim for, declared through transform_action_spec
        assert isinstance(spec, Bounded)
        assert torch.equal(spec.space.low, torch.full((LANES, 1), st.system.param_low, dtype=torch.float64))
        assert torch.equal(spec.space.high, torch.full((LANES, 1), st.system.param_high, dtype=torch.float64))
    assert isinstance(env.base_env.action_spec, Bounded)  # the base env's own spec is left as it was
    assert set(env.observation_spec.keys()) >= {"lyapunov", "lyapunov_violation"} | (
        set(FILTER_KEYS) if kind == "filter" else set())


# ---- SerialEnv / ParallelEnv of transformed envs ------------------------------------------------
@kinds
@cases
def test_serial_env_of_transformed_envs_steps_each_worker_like_a_single_env(kind, system):
    st = Stack(kind, system)
    env = SerialEnv(2, st.env)
    try:
        check_env_specs(env)
        gen = torch.Generator().manual_seed(1)
        td = env.reset()
        actions = torch.stack([st.actions(0, gen, "nan"), st.actions(1, gen, "uniform")])
        out = env.step(td.set("action", actions))["next"]
        for i in range(2):  # each worker's step is a single env's for its actions
            single = st.env()
            ref = single.step(single.reset().set("action", actions[i]))["next"]
            _same(out[i].exclude("step_count"), ref)
    finally:
        env.close()


def _parallel_case(kind):
    marks = [] if kind == "filter" else [pytest.mark.slow]  # (tests/test_transforms.py runs the others quick)
    return pytest.param(kind, marks=marks, id=kind)


@pytest.mark.parametrize("kind", [_parallel_case(k) for k in KINDS])
def test_parallel_env_of_transformed_envs(kind):
    st = Stack(kind, "pendulum", lanes=2)
    env = ParallelEnv(2, functools.partial(_worker_env, kind), mp_start_method=START_METHOD)
    try:
        check_env_specs(env)
        gen = torch.Generator().manual_seed(2)
        td = env.reset()
        actions = torch.stack([st.actions(1, gen, "inf"), st.actions(2, gen, "huge")])
        if kind == "discrete":  # the workers' buffers hold the action spec's shape and dtype: indices
            actions = torch.tensor([[0, 5], [-3, 2]])
        out = env.step(td.set("action", actions))["next"]
        assert not out["lyapunov_violation"].any()
        for i in range(2):
            single = _worker_env(kind)
            _same(out[i], single.step(single.reset().set("action", actions[i]))["next"])
    finally:
        env.close()


def _worker_env(kind: str) -> TransformedEnv:
    return Stack(kind, "pendulum", lanes=2).env()


# ---- the transform on top of a batched env ------------------------------------------------------
@kinds
def test_the_transform_on_a_batched_env_works_or_refuses_in_one_error(kind):
    st = Stack(kind, "double_integrator", lanes=2)
    env = TransformedEnv(SerialEnv(2, st.base), Compose(*st.others(), st.transform()))
    try:
        if kind == "filter":  # the filter acts inside the integrator: it belongs in each worker
            with pytest.raises(TypeError, match="inside a CLFEnv whose action is the raw torque .*got SerialEnv"):
                env.reset()
            return
        check_env_specs(env)
        gen = torch.Generator().manual_seed(3)
        actions = torch.stack([st.actions(0, gen, "nan"), st.actions(1, gen, "uniform")])
        out = env.step(env.reset().set("action", actions))["next"]
        ref = TransformedEnv(st.base(), Compose(*st.others(), st.transform()))
        for i in range(2):
            _same(out[i], ref.step(ref.reset().set("action", actions[i]))["next"])
    finally:
        env.close()


# ---- clone() and deepcopy ------------------------------------------------------------------------
@pytest.mark.parametrize("how", ["clone", "deepcopy"])
@kinds
@cases
def test_a_copy_onto_a_second_env_behaves_exactly_like_a_fresh_transform(kind, system, how):
    st = Stack(kind, system)
    first = st.env()
    _trajectory(first, st, 2)  # the original has acted on its env
    original = first.transform[-1]
    before = original.state_dict()
    twin = original.clone() if how == "clone" else copy.deepcopy(original)
    assert twin is not original and twin.parent is None
    for name, value in twin.state_dict().items():  # nothing shared, nothing carried over
        assert value.data_ptr() != before[name].data_ptr()
    if how == "clone":  # the first way the issue attached one: append_transform
        second = TransformedEnv(st.base(), Compose(*st.others()))
        second.append_transform(twin)
    else:  # the second: a Compose built around it
        second = TransformedEnv(st.base(), Compose(*st.others(), twin))
    _same(_trajectory(second, st, 4), _trajectory(st.env(), st, 4))
    for name, value in original.state_dict().items():  # the copy's steps left the original alone
        assert torch.equal(value, before[name])
    if kind == "filter":
        assert twin.totals["lane_steps"] == 4 * LANES and original.totals["lane_steps"] == 2 * LANES


def test_the_same_filter_instance_is_refused_by_a_second_env():
    st = Stack("filter", "pendulum")
    env = st.env()
    flt = env.transform[-1]
    with pytest.raises(AttributeError, match="already set. Call `transform.clone"):
        TransformedEnv(st.base(), flt)
    with pytest.raises(AttributeError, match="already set"):
        Compose(LyapunovConstraint(st.system), flt)
    td = _level_set_start(env, st, torch.Generator().manual_seed(4), 0)
    _assert_integrated(st, td, env.step(td)["next"], True)  # the env it sits in still filters


# ---- Compose, and several stacks on one base env ------------------------------------------------
@kinds
@cases
def test_nested_compose_equals_the_flat_stack(kind, system):
    st = Stack(kind, system)
    nested = TransformedEnv(st.base(), Compose(Compose(*st.others()), Compose(st.transform())))
    check_env_specs(nested)
    _same(_trajectory(nested, st, 3), _trajectory(st.env(), st, 3))


@cases
def test_several_stacks_on_one_base_env_each_integrate_their_own_loop(system):
    """A filtered and an unfiltered stack share one CLFEnv (as TorchRL's auto-unwrap makes them)."""
    st = Stack("filter", system)
    base = st.base()
    filtered = TransformedEnv(base, Compose(LyapunovConstraint(st.system), CLFSafetyFilter(0.0)))
    raw = TransformedEnv(base, Compose(LyapunovConstraint(st.system)))
    wrapped = TransformedEnv(filtered, StepCounter(), auto_unwrap=True)  # onto the same base, with clones
    assert wrapped.base_env is base
    gen = torch.Generator().manual_seed(5)
    for k, (env, with_filter) in enumerate(((filtered, True), (raw, False), (wrapped, True), (raw, False))):
        td = _level_set_start(env, st, gen, k)
        _assert_integrated(st, td, env.step(td)["next"], with_filter)
    assert filtered.transform[-1].totals["lane_steps"] == LANES  # the clone counts its own steps
    assert wrapped.transform[1].totals["lane_steps"] == LANES


# ---- insert / pop ---------------------------------------------------------------------------------
@kinds
@cases
def test_insert_and_pop_change_what_the_base_env_integrates_with_the_stack(kind, system):
    st = Stack(kind, system)
    env = TransformedEnv(st.base(), Compose(*st.others()))
    gen = torch.Generator().manual_seed(6)
    index = len(env.transform)

    def step_and_check(with_transform: bool, k: int) -> None:
        td = _level_set_start(env, st, gen, k)
        out = env.step(td)["next"]
        _assert_integrated(st, td, out, with_transform and kind == "filter")
        if with_transform:  # and the same as a fresh stack's step
            fresh = st.env()
            _same(out, fresh.step(td.clone())["next"])

    step_and_check(False, 0)
    env.insert_transform(index, st.transform())
    check_env_specs(env)
    for k in (1, 2):
        step_and_check(True, k)
    popped = env.transform.pop(index)
    assert type(popped) is type(st.transform())
    for k in (3, 4):
        step_and_check(False, k)


# ---- no env -----------------------------------------------------------------------------------------
@kinds
@cases
def test_the_transform_without_an_env(kind, system):
    st = Stack(kind, system)
    gen = torch.Generator().manual_seed(7)
    state = st.inner.start_state(LANES) + 0.1 * torch.rand(LANES, st.inner.state_dim, generator=gen,
                                                             dtype=torch.float64)
    action = torch.cat([st.actions(k, gen) for k in range(len(ADVERSARIES))])
    n = action.shape[0]
    td = TensorDict(observation=state.repeat(len(ADVERSARIES), 1), action=action, batch_size=[n])
    if kind == "constraint":
        out = st.transform()(td.clone())
        w, corrected = st.transform().map_action(action)
        assert torch.equal(out["action"], w) and torch.equal(out["action_corrected"], corrected)
        assert ((w >= st.system.param_low) & (w <= st.system.param_high)).all()
    elif kind == "discrete":
        out = st.transform()(td.clone())
        index = torch.where(torch.isfinite(action), action, -1).long().squeeze(-1)
        inside = (index >= 0) & (index < len(st.values))
        expected = torch.tensor(st.values, dtype=torch.float64)[index.clamp(0, len(st.values) - 1)]
        assert torch.equal(out["action"].squeeze(-1)[inside], expected[inside])
        assert out["action"].squeeze(-1)[~inside].isnan().all()  # the constraint maps these, and counts them
    else:
        with pytest.raises(ValueError, match="needs the system"):
            st.transform()(td.clone())
        assert st.transform().inv(td.clone()).keys() == td.keys()  # no env to hand a feedback to
        out = CLFSafetyFilter(0.0, system=st.system)(td.clone())
        nominal = env_clamp(st, action)
        info = st.filtered().intervention(td["observation"], nominal)
        assert torch.equal(out["filter_nominal"], nominal) and torch.equal(out["filter_applied"], info["applied"])
        assert torch.equal(out["filter_infeasible"], ~info["feasible"])


def env_clamp(st: Stack, action: torch.Tensor) -> torch.Tensor:
    """What the env applies as the nominal torque (its own last line of defence)."""
    return CLFEnv(st.system, action.shape[0]).clamp_param(action)


def test_the_filter_refuses_a_system_other_than_its_envs():
    env = Stack("filter", "pendulum").env()
    env.transform[-1].system = make_system("pendulum", u_max=0.2)
    with pytest.raises(ValueError, match="CLFSafetyFilter was given"):
        env.reset()


# ---- a replay buffer of collected steps ----------------------------------------------------------
@kinds
@cases
def test_collected_steps_from_a_replay_buffer_pass_through_the_transform(kind, system):
    st = Stack(kind, system)
    rollout = _trajectory(st.env(), st, 3)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(64), sampler=SamplerWithoutReplacement(), batch_size=6)
    rb.extend(rollout.reshape(-1))
    batch = rb.sample()
    recorded = batch["next"].clone()
    if kind == "filter":  # the filter outside an env recomputes its log from (observation, action): as logged
        flt = CLFSafetyFilter(0.0, system=st.system)
        _same(flt(batch.clone())["next"].select(*FILTER_KEYS), recorded.select(*FILTER_KEYS))
        # as the buffer's own transform: extend stores the steps as they are, sample recomputes the log
        steps = rollout.reshape(-1).exclude(*[("next", key) for key in FILTER_KEYS])
        rb_with = TensorDictReplayBuffer(storage=LazyTensorStorage(64), batch_size=6, transform=flt.clone())
        rb_with.extend(steps)
        assert "filter_applied" not in rb_with.storage[:]["next"].keys()
        sampled = rb_with.sample()
        logged = rollout.reshape(-1)[sampled["index"]]["next"]
        _same(sampled["next"].select(*FILTER_KEYS), logged.select(*FILTER_KEYS))
        return
    mapped = Compose(*st.others(), st.transform()).inv(batch.select("action"))  # the env's order: last first
    assert torch.equal(mapped["action"], recorded["applied_param"])
    assert torch.equal(mapped["action_corrected"], recorded["action_corrected"])


# ---- adversarial actions: 0 rises, and the filter logs what the env applies ------------------------
@kinds
@cases
def test_adversarial_actions_through_a_cloned_transform_never_raise_l(kind, system):
    st = Stack(kind, system, integrator=_accurate(system, kind), lanes=4)
    used = st.env()
    _trajectory(used, st, 1)
    env = TransformedEnv(st.base(), Compose(*st.others(), used.transform[-1].clone()))
    reference = CLFEnv(st.filtered(), st.lanes, integrator=st.integrator) if kind == "filter" else None
    gen = torch.Generator().manual_seed(8)
    violations = 0
    steps = 1 if (system, kind) == ("cart_pole", "filter") else 2  # (eager dopri5: its cost is its attempts)
    for adversary in ADVERSARIES:
        td = env.reset()
        for k in range(steps):
            td["action"] = st.actions(k, gen, adversary)
            td, root = env.step_and_maybe_reset(td)
            nxt = td["next"]
            violations += int(nxt["lyapunov_violation"].sum())
            assert torch.isfinite(nxt["observation"]).all() and not nxt["outside_certified_set"].any()
            if reference is not None:
                nominal = nxt["filter_nominal"]
                assert torch.equal(nominal, nxt["applied_param"])  # the constraint's mapped torque
                assert torch.equal(nxt["filter_applied"], st.filtered().controller(td["observation"], nominal))
                ref = reference.step_tensors(td["observation"], td["time"], nominal)
                assert torch.equal(nxt["observation"], ref["observation"])  # the env integrated the filtered loop
            td = root
    assert violations == 0


@pytest.mark.slow
@kinds
@cases
def test_adversarial_actions_through_a_cloned_transform_never_raise_l_long(kind, system):
    st = Stack(kind, system, integrator=_accurate(system, kind), lanes=32)
    env = TransformedEnv(st.base(), Compose(*st.others(), st.env().transform[-1].clone()))
    steps = 4 if (system, kind) == ("cart_pole", "filter") else 12
    gen = torch.Generator().manual_seed(9)
    violations = 0
    for adversary in ADVERSARIES:
        td = env.reset()
        for k in range(steps):
            td["action"] = st.actions(k, gen, adversary)
            td, root = env.step_and_maybe_reset(td)
            violations += int(td["next", "lyapunov_violation"].sum())
            if kind == "filter":
                nominal = td["next", "filter_nominal"]
                assert torch.equal(td["next", "filter_applied"], st.filtered().controller(td["observation"], nominal))
            td = root
    assert violations == 0


# ---- one cast of the action to the env's dtype ---------------------------------------------------
def test_constrained_step_casts_a_float32_action_as_the_inverse_does():
    env = safe_rl.make_env("pendulum", num_envs=3, integrator=FAST)
    step = ConstrainedStep(env)
    root = env.reset()
    action = torch.tensor([[math.nan], [0.1], [7.0]], dtype=torch.float32)
    ours = step(root["observation"], root["time"], action)
    theirs = env.step(root.set("action", action))["next"]
    for key, value in ours.items():
        assert value.dtype == theirs[key].dtype and torch.equal(value.nan_to_num(-7), theirs[key].nan_to_num(-7)), key
    assert ours["applied_param"].dtype == torch.float64


@pytest.mark.parametrize("system", SYSTEMS)
@pytest.mark.parametrize("mode", ["parameter", "discrete", "filtered torque"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_a_partial_reset_audits_every_lane_it_returns(system, mode, dtype):
    """A kept lane the caller broke (NaN, a far state) is flagged by the reset itself; a lane the env
    stepped comes back exactly as handed in; the restarted lane carries the start's audit."""
    kwargs = {"parameter": {}, "discrete": {"discrete_values": [0.0, 1.0]},
              "filtered torque": {"action": "torque", "safety_filter": 0.0}}[mode]
    if mode == "discrete":
        probe = make_system(system)
        kwargs["discrete_values"] = [probe.param_low, probe.param_high]
    env = safe_rl.make_env(system, num_envs=4, integrator=FAST, dtype=dtype, **kwargs)
    inner = env.base_env.system
    td = env.reset()
    td["action"] = env.action_spec.rand()
    td = env.step(td)["next"].exclude("reward", "done", "terminated", "truncated")
    stepped = td.clone()
    obs = td["observation"].clone()
    obs[0, 0] = math.nan
    obs[1] = 1e60 if dtype == torch.float64 else 1e30  # finite, far outside every certified set
    td["observation"] = obs
    out = env.reset(td.set("_reset", torch.tensor([[False], [False], [True], [False]])))
    kept_flags = stepped["lyapunov_violation"].squeeze(-1).tolist()  # never cleared
    assert out["lyapunov_violation"].squeeze(-1).tolist() == [True, kept_flags[1], False, kept_flags[3]]
    assert out["outside_certified_set"][:2].squeeze(-1).tolist() == [True, True]
    start = inner.start_state(1, dtype=torch.float64, device="cpu")
    assert torch.equal(out["lyapunov"][2].double(), inner.lyapunov(start).to(dtype).double())
    assert torch.equal(out["lyapunov"][1].double(), inner.lyapunov(obs[1:2].double()).to(dtype).double())
    # the lane the env stepped itself: its state and flags as handed in, the L of the state it holds,
    # and flagged outside if the step left the set (the step's own flag is about where it started)
    held = stepped["observation"][3:4].double()
    # (FAST is coarse: a lane its refinement cannot keep within L's allowance ends NaN, flagged)
    torch.testing.assert_close(out["observation"][3], stepped["observation"][3], rtol=0, atol=0, equal_nan=True)
    torch.testing.assert_close(out["lyapunov"][3:4].double(), inner.lyapunov(held).unsqueeze(-1).to(dtype).double(),
                               rtol=0, atol=0, equal_nan=True)
    left = not bool(inner.in_certified_set(held, env.transform[0].tolerance).all())
    assert out["outside_certified_set"][3].item() == (stepped["outside_certified_set"][3].item() or left)
