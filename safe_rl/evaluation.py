"""Roll out held base-controller parameters through the constrained env.

:func:`parameter_steps` is the one such rollout (the constant-``w`` trial of ``safe-rl evaluate``,
the best constant parameter of :mod:`safe_rl.price_of_safety.bounds`, the safe seed of
:mod:`safe_rl.price_of_safety.time_optimal` and the continuations of :mod:`safe_rl.price_of_safety.safe_family` all step through
it); :func:`trial_end_times` reads its goal entries.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass, field

import torch
from torchrl.envs import TransformedEnv

from safe_rl.envs.factory import make_env
from safe_rl.envs.tensor_step import ConstrainedStep
from safe_rl.integration.integrator import IntegratorConfig
from safe_rl.transforms.lyapunov_constraint import uncovered_step


@dataclass
class RolloutSummary:
    """What one constant-``w`` trial did; ``trace`` holds per-decision samples for plots."""

    system: str
    w: float
    applied_w: float
    end_time: float  # seconds; NaN if truncated
    steps: int
    truncated: bool
    min_lyapunov: float
    violations: int
    corrections: int
    trace: dict[str, list[float]] = field(default_factory=dict, repr=False)
    periodic: tuple[str, ...] = ()

    def as_dict(self, with_trace: bool = False) -> dict:
        """JSON-ready fields (the trace only on request)."""
        out = asdict(self)
        if not with_trace:
            out.pop("trace")
        out.pop("periodic")
        return out


def parameter_steps(env: TransformedEnv, action: torch.Tensor, *, start: torch.Tensor | None = None,
                    leading: torch.Tensor | None = None,
                    horizon: int | None = None) -> Iterator[dict[str, torch.Tensor]]:
    """The one rollout of held parameters through the constrained env: each decision's ``next``
    entries of every lane of ``env`` (what ``env.step`` writes, by
    :class:`~safe_rl.envs.tensor_step.ConstrainedStep`: the action mapped into the safe range,
    the env's interval, the audit).

    Lane ``i`` sends ``leading[i, k]`` at its decision ``k`` while ``k < leading.shape[1]``, then
    ``action[i]`` (``(N, 1)``) at every decision after. It starts from the env's reset state, or
    from ``start`` (``(N, n)`` states at time 0, any number of lanes ``N``). A lane whose trial has ended (``done``)
    is no longer stepped: its entries stay those of its last step. The rollout ends when every
    lane is done or after ``horizon`` decisions (default: the env's trial limit); a caller may
    stop early by breaking out.

    Examples:
        >>> import torch, safe_rl
        >>> env = safe_rl.make_env("double_integrator", num_envs=2)
        >>> action = torch.tensor([[0.31], [float("nan")]], dtype=torch.float64)
        >>> steps = list(parameter_steps(env, action))
        >>> len(steps), steps[-1]["done"].squeeze(-1).tolist(), steps[0]["action_corrected"].squeeze(-1).tolist()
        (57, [True, True], [False, True])
    """
    step = ConstrainedStep(env)
    base = env.base_env
    n = base.batch_size[0] if start is None else start.shape[0]
    if action.shape != (n, 1):
        raise ValueError(f"action must have shape ({n}, 1), got {tuple(action.shape)}")
    leading = action[:, :0] if leading is None else leading
    if leading.ndim != 2 or leading.shape[0] != n:
        raise ValueError(f"leading must have shape ({n}, decisions), got {tuple(leading.shape)}")
    if start is None:
        fresh = base.reset_tensors()
        x, t = fresh["observation"], fresh["time"]
    else:
        x, t = start.to(base.dtype), torch.zeros(n, 1, dtype=base.dtype, device=base.device)
    lanes = torch.arange(n, device=base.device)
    entries: dict[str, torch.Tensor] | None = None
    for k in range(base.max_steps if horizon is None else int(horizon)):
        a = leading[lanes, k:k + 1] if k < leading.shape[1] else action[lanes]
        out = step(x[lanes], t[lanes], a)
        if entries is None:
            entries = out
        else:  # the running lanes' entries, the others' kept
            entries = {key: value.index_copy(0, lanes, out[key]) for key, value in entries.items()}
        yield entries
        x, t = entries["observation"], entries["time"]
        lanes = lanes[~out["done"].squeeze(-1)]
        if lanes.numel() == 0:
            return


def trial_end_times(entries: Iterable[dict[str, torch.Tensor]], *, until_first: bool = False
              ) -> tuple[torch.Tensor, int]:
    """``(end_times (N,), lane_steps)`` of a rollout (:func:`parameter_steps`): each lane's time of
    its goal entry (NaN if it ended truncated or had not arrived when the rollout stopped) and
    the lane-steps taken. ``until_first``: stop after the first decision in which some lane
    arrives (the others cannot be faster).

    Examples:
        >>> import torch, safe_rl
        >>> env = safe_rl.make_env("double_integrator", num_envs=2)
        >>> end, spent = trial_end_times(parameter_steps(env, torch.tensor([[0.31], [1.0]], dtype=torch.float64)))
        >>> [round(v, 3) for v in end.tolist()], spent
        ([2.911, 24.579], 276)
    """
    end, finished, spent = None, None, 0
    for nxt in entries:
        done, arrived = nxt["done"].squeeze(-1).cpu(), nxt["terminated"].squeeze(-1).cpu()
        if end is None:
            end = torch.full(done.shape, math.nan, dtype=torch.float64)
            finished = torch.zeros_like(done)
        spent += int((~finished).sum())
        new = done & ~finished
        end = torch.where(new & arrived, nxt["time"].squeeze(-1).cpu().double(), end)
        finished |= done
        if until_first and bool((new & arrived).any()):
            break
    if end is None:
        raise ValueError("trial_end_times needs a rollout of at least one decision")
    return end, spent


def rollout_constant(system: str, w: float, *, integrator: IntegratorConfig | None = None,
                     device: str = "cpu", max_steps: int | None = None, **system_kwargs) -> RolloutSummary:
    """One trial from the start state with the agent always sending ``w``.

    ``system_kwargs`` reach the system's constructor (e.g. ``damping=0.05`` for the pendulum).

    Examples:
        >>> from safe_rl.evaluation import rollout_constant
        >>> s = rollout_constant("pendulum", 0.225)
        >>> 18.5 < s.end_time < 19.5, s.violations
        (True, 0)
    """
    env = make_env(system, num_envs=1, integrator=integrator, device=device, max_steps=max_steps, **system_kwargs)
    sys_ = env.base_env.system
    td = env.reset()
    action = torch.full((1, 1), float(w), dtype=env.base_env.dtype, device=device)
    trace: dict[str, list[float]] = {name: [] for name in ("time", *sys_.state_names, "u", "lyapunov")}

    def record(state: torch.Tensor, time: torch.Tensor, applied: torch.Tensor) -> None:
        trace["time"].append(float(time))
        for i, name in enumerate(sys_.state_names):
            trace[name].append(float(state[0, i]))
        trace["u"].append(float(sys_.controller(state, applied)[0, 0]))
        trace["lyapunov"].append(float(sys_.lyapunov(state)[0]))

    violations = corrections = steps = 0
    applied = env.base_env.clamp_param(action)
    record(td["observation"], td["time"], applied)
    min_l = float(sys_.lyapunov(td["observation"])[0])
    for nxt in parameter_steps(env, action):
        steps += 1
        violations += int(uncovered_step(nxt).sum())
        corrections += int(nxt["action_corrected"].sum())
        applied = nxt["applied_param"]
        min_l = min(min_l, float(nxt["lyapunov"].min()))
        record(nxt["observation"], nxt["time"], applied)
    truncated = bool(nxt["truncated"].any())
    end = math.nan if truncated else float(nxt["time"])
    return RolloutSummary(system=system, w=float(w), applied_w=float(applied), end_time=end, steps=steps,
                          truncated=truncated, min_lyapunov=min_l, violations=violations,
                          corrections=corrections, trace=trace,
                          periodic=tuple(n for n, p in zip(sys_.state_names, sys_.periods) if p is not None))


def plot_rollout(summary: RolloutSummary, path: str) -> None:
    """θ(t), θ̇(t), u(t), L(t) (or the system's own state names) in stacked panels."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tr = summary.trace
    names = [k for k in tr if k != "time"]
    fig, axes = plt.subplots(len(names), 1, figsize=(8, 2.0 * len(names)), sharex=True)
    for ax, name in zip(axes, names):
        ys = list(tr[name])
        if name in summary.periodic:  # break the line where an angle wraps
            ys = [math.nan if i and abs(y - ys[i - 1]) > math.pi else y for i, y in enumerate(ys)]
        ax.step(tr["time"], ys, where="post") if name == "u" else ax.plot(tr["time"], ys)
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time (s)")
    end = "truncated" if summary.truncated else f"end-time {summary.end_time:.3f} s"
    axes[0].set_title(f"{summary.system}, constant w = {summary.w:g} ({end})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
