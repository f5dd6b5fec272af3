"""The fastest state-dependent policy of a system's safe controller family found by rollout.

Every agent of Table 1 picks ``w ∈ [param_low, param_high]`` per decision interval, so its
end-time can never beat the best *policy* ``x ↦ w`` of the family with ``w`` held over each
interval: the ceiling every learner is measured against. That policy is the solution of an
optimal-control problem inside the family; :func:`best_family_policy` approaches it by
**rollout** (one step of policy iteration, Bertsekas): at each decision, every candidate first
value ``w`` (a grid, or every sequence of ``lookahead`` values from it) is followed by every
*base* policy (constant parameters), all as lanes of one env, and the first value of the
fastest continuation is applied. Because the base policies are among the candidates'
continuations, the estimate can only fall from one decision to the next: the policy found is
never slower than the best base policy from the start (rollout's cost improvement), and each
of its steps is a real step of the constrained env (:func:`safe_rl.evaluation.parameter_steps`:
the same integrator, the safety transform's range and audit), so the time it reports is
achieved, an upper bound on the family's optimum.

Examples:
    >>> from safe_rl.price_of_safety.safe_family import best_family_policy
    >>> r = best_family_policy("double_integrator", values=5, bases=[0.31])
    >>> r.end_time <= r.base_time
    True
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
import torch

from safe_rl.envs.factory import make_env
from safe_rl.evaluation import parameter_steps, trial_end_times
from safe_rl.integration.integrator import IntegratorConfig
from safe_rl.systems.base import ControlAffineSystem


@dataclass
class FamilyPolicyResult:
    """The rollout policy's trial and what it was compared with."""

    end_time: float  # the rollout policy's end-time from the start (inf if it never arrived)
    params: list[float]  # the w it applied at each decision
    base_time: float  # the fastest base (constant) policy from the start
    base_param: float  # which constant that was
    values: int  # candidate first values per decision
    lookahead: int
    lane_steps: int  # env lane-steps spent


def _finish(env, x: torch.Tensor, first: torch.Tensor, base: torch.Tensor, horizon: int):
    """End-times (s, from ``x``) of lanes that apply the rows of ``first`` then ``base`` constantly,
    through the constrained env (:func:`~safe_rl.evaluation.parameter_steps`).

    Returns ``(end_times, lane_steps)``; lanes still out of the goal after ``horizon`` decisions,
    or once some lane has arrived before they could (they cannot be the fastest), count as ``inf``.
    """
    if horizon < 1:
        return torch.full((x.shape[0],), math.inf, dtype=torch.float64), 0
    steps = parameter_steps(env, base.unsqueeze(-1), start=x, leading=first, horizon=horizon)
    end, spent = trial_end_times(steps, until_first=True)
    return torch.nan_to_num(end, nan=math.inf), spent


def _pick(end: torch.Tensor, first_values: torch.Tensor, previous: float) -> int:
    """The fastest candidate; among equally fast ones, the first value closest to ``previous``
    (so that where ``w`` does not matter, e.g. inside the safe goal region, it is not changed)."""
    best = end.min()
    ties = (end <= best).nonzero().squeeze(-1)
    return int(ties[torch.argmin((first_values[ties].double().cpu() - previous).abs())])


def best_family_policy(system: str | ControlAffineSystem, *, values: int = 17, bases: list[float] | None = None,
                       lookahead: int = 1, integrator: IntegratorConfig | None = None, device: str = "cpu",
                       horizon: int | None = None, **system_kwargs) -> FamilyPolicyResult:
    """Rollout over the family's parameter (see the module docstring).

    Args:
        system: a registered name or a system instance.
        values: candidate values per decision, evenly spaced over ``[param_low, param_high]``
            (the ``bases`` are added).
        bases: constant parameters to continue with (default: 7 evenly spaced values).
        lookahead: decisions chosen jointly before the base takes over (``values ** lookahead``
            sequences per base: cost grows fast).
        integrator: the env's integrator (default: the env's).
        horizon: decisions before a continuation counts as never arriving (default: the
            system's trial limit).
    """
    # a horizon given is the env's trial limit too (which then ends no continuation before it)
    env = make_env(system, num_envs=1, integrator=integrator, device=device,
                   max_steps=None if horizon is None else int(horizon), **system_kwargs)
    base_env = env.base_env
    sys_ = base_env.system
    if values < 1 or lookahead < 1:
        raise ValueError(f"values and lookahead must be >= 1, got {values} and {lookahead}")
    lo, hi = sys_.param_low, sys_.param_high
    base_list = sorted(set(np.linspace(lo, hi, 7).tolist() if bases is None else [float(b) for b in bases]))
    if any(not lo <= b <= hi for b in base_list):
        raise ValueError(f"bases must lie in [{lo}, {hi}], got {base_list}")
    grid = torch.tensor(sorted(set(np.linspace(lo, hi, values).tolist()) | set(base_list)), dtype=base_env.dtype,
                        device=device)
    base = torch.tensor(base_list, dtype=base_env.dtype, device=device)
    horizon = base_env.max_steps if horizon is None else int(horizon)
    combos = torch.tensor(list(itertools.product(range(len(grid)), repeat=lookahead)), device=device)
    first = grid[combos].repeat_interleave(len(base), 0)  # (sequences × bases, lookahead)
    cont = base.repeat(len(combos))

    x = sys_.start_state(1, dtype=base_env.dtype, device=device)
    start_times, spent = _finish(env, x.expand(len(base), -1), torch.empty(len(base), 0, dtype=base.dtype,
                                                                            device=device), base, horizon)
    k_best = int(torch.argmin(start_times))
    base_time, base_param = float(start_times[k_best]), float(base[k_best])
    params: list[float] = []
    elapsed, estimate = 0.0, base_time  # the fastest continuation known so far (from the start)
    for decision in range(horizon):
        # a continuation slower than the known one is never picked: stop integrating it there
        left = horizon - decision if not math.isfinite(estimate) else \
            min(horizon - decision, int(math.ceil((estimate - elapsed) / base_env.dt + 1e-9)))
        end, used = _finish(env, x.expand(len(first), -1), first, cont, left)
        spent += used
        estimate = min(estimate, elapsed + float(end.min()))
        if not bool(torch.isfinite(end).any()):
            return FamilyPolicyResult(math.inf, params, base_time, base_param, len(grid), lookahead, spent)
        w = first[_pick(end, first[:, 0], params[-1] if params else base_param), :1].reshape(1, 1)
        out = next(parameter_steps(env, w, start=x, horizon=1))  # the decision taken
        spent += 1
        params.append(float(w))
        if bool(out["terminated"].any()):
            return FamilyPolicyResult(elapsed + float(out["time"]), params, base_time, base_param, len(grid),
                                      lookahead, spent)
        x, elapsed = out["observation"], elapsed + base_env.dt
    return FamilyPolicyResult(math.inf, params, base_time, base_param, len(grid), lookahead, spent)
