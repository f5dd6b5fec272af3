"""Roll out a constant-parameter base controller through the constrained env."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import torch

from safe_rl.envs.factory import make_env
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


def constant_parameter_steps(env, action: torch.Tensor):
    """Each step's ``next`` tensordict of every lane of ``env`` sending its constant ``action``
    (``(N, 1)``) from the reset state, until every lane's trial has ended (the one constant-``w``
    rollout: :func:`rollout_constant` and :func:`safe_rl.bounds.constant_parameter_end_times`).

    A lane whose trial ended keeps stepping from where it stopped until the last one ends;
    callers read each lane's first ``done``. A caller may stop early by breaking out.
    """
    finished = torch.zeros(env.batch_size[0], dtype=torch.bool, device=env.device)
    td = env.reset()
    for _ in range(env.base_env.max_steps):
        nxt = env.step(td.set("action", action))["next"]
        yield nxt
        finished |= nxt["done"].squeeze(-1)
        if bool(finished.all()):
            return
        td = nxt.exclude("reward", "done", "terminated", "truncated")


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
    for nxt in constant_parameter_steps(env, action):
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
