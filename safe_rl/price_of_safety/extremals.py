"""Global minimum time under the torque bound alone, by a scan of Pontryagin extremals.

For ``ẋ = f(x) + g(x)·u`` with ``low ≤ u ≤ high`` and the cost ``∫ 1 dt``, Pontryagin's
principle says that an optimal control minimises ``H = 1 + pᵀ(f(x) + g(x)·u)`` along the
trajectory, with the costate ``ṗ = −∂H/∂x``. ``H`` is linear in ``u``, so the optimal control
is bang-bang, ``u_i = low_i`` where the switching function ``(pᵀg)_i > 0`` and ``high_i``
where it is negative (a singular arc needs ``pᵀg ≡ 0`` on an interval; for the pendulum that
forces ``p ≡ 0``, which no extremal has). The costate equation is linear and homogeneous in
``p``, so a positive rescaling of ``p(0)`` changes nothing: every extremal from the start
state is fixed by the *direction* of ``p(0)``, one angle for a two-dimensional state.

:func:`scan_extremals` integrates a whole fan of such directions as lanes of one batched RK4
(:func:`extremal_rk4_step`; the costate by automatic differentiation of the system's own ``f``
and ``g``, nothing written twice) and records each one's first entry into the goal. Since the optimal trajectory is one
of these extremals and every extremal is a feasible torque-bounded control, the fastest entry
over a dense enough fan *is* the global minimum time (for a two-dimensional state, where the
fan is a dense grid of the circle; for larger states the directions are sampled and the result
is the best extremal found, stated as such). :func:`time_optimal_by_extremals` then sharpens the
fastest basins with finer fans and smaller steps, and :func:`bang_bang_replay` checks the final
figure independently: ``scipy.integrate.solve_ivp`` integrates the state alone under the switch
times found, with the goal entry located as an event.

Examples:
    >>> from safe_rl.systems import DoubleIntegrator
    >>> from safe_rl.price_of_safety.extremals import time_optimal_by_extremals
    >>> r = time_optimal_by_extremals(DoubleIntegrator(), directions=720, horizon=3.0, step=0.01)
    >>> round(r.end_time, 3)  # the exact bang-bang optimum to the goal ball: 1.9296 s
    1.93
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

from safe_rl.systems.base import ControlAffineSystem


@dataclass
class ExtremalResult:
    """The fastest extremal found and how it was found."""

    end_time: float  # first entry into the goal (inf if no extremal entered within the horizon)
    costate: list[float]  # p(0) of that extremal (unit length)
    switch_times: list[float]  # where the bang-bang torque changes sign
    torques: list[float]  # the torque on each arc (one more than switch_times)
    replayed_time: float  # the state alone, integrated by solve_ivp under those arcs
    directions: int  # how many costate directions were scanned
    exhaustive: bool  # a dense grid of every direction (2-D state) or a sample of them
    entered: int  # how many scanned extremals reached the goal before the first fan's scan ended
    candidates: list[float] = field(default_factory=list)  # refined end-times of the best basins


def _bang(s: torch.Tensor, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
    """The control that minimises ``sᵀu`` over the box: ``low`` where ``s > 0``, else ``high``."""
    return torch.where(s > 0, low, high)


def hamiltonian_field(system: ControlAffineSystem, x: torch.Tensor, p: torch.Tensor,
                      u: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(ẋ, ṗ, pᵀg)`` of the minimum-time extremal through ``(x, p)``, all ``(N, ·)``.

    ``u`` defaults to the bang-bang minimiser of ``H``; ``ṗ = −∂H/∂x`` with ``u`` held (it is
    piecewise constant), by autograd of the system's own ``f`` and ``g``.
    """
    low, high = system.control_low.to(x), system.control_high.to(x)
    if system.control_dim != 1:
        raise ValueError(f"the extremal field handles one control input, got {system.control_dim}")
    with torch.enable_grad():
        xg = x.detach().requires_grad_(True)
        g = system.g(xg)[..., 0]  # (N, n): the one input's column
        s = (p * g).sum(-1, keepdim=True)  # (N, 1) switching function pᵀg
        if u is None:
            u = _bang(s.detach(), low, high)
        xdot = system.f(xg) + g * u
        if xdot.requires_grad:  # ∂H/∂x = (∂ẋ/∂x)ᵀ p: one vector-Jacobian product
            (dh_dx,) = torch.autograd.grad(xdot, xg, grad_outputs=p, allow_unused=True)
        else:  # dynamics that do not depend on the state (e.g. ẋ = u): the costate is constant
            dh_dx = None
    if dh_dx is None:
        dh_dx = torch.zeros_like(x)
    return xdot.detach(), -dh_dx, s.detach()


def costate_directions(n: int, count: int, dtype=torch.float64) -> tuple[torch.Tensor, bool]:
    """``(directions (count, n), exhaustive)``: a uniform grid of the circle for ``n = 2``, else
    scrambled Sobol points mapped onto the sphere ``S^{n−1}``."""
    if n == 1:
        return torch.tensor([[1.0], [-1.0]], dtype=dtype), True
    if n == 2:
        psi = (torch.arange(count, dtype=dtype) + 0.5) * (2 * math.pi / count)
        return torch.stack((torch.cos(psi), torch.sin(psi)), -1), True
    from scipy.stats import norm, qmc

    u = qmc.Sobol(n, scramble=True, seed=0).random(count).clip(1e-12, 1 - 1e-12)
    d = torch.as_tensor(norm.ppf(u), dtype=dtype)
    return d / d.norm(dim=-1, keepdim=True), False


def extremal_rk4_step(system: ControlAffineSystem, x: torch.Tensor, p: torch.Tensor,
                      step: float) -> tuple[torch.Tensor, torch.Tensor]:
    """One classical RK4 step of the state–costate field (:func:`hamiltonian_field`).

    The same step as :func:`safe_rl.integration.rk4.integrate_rk4` with one substep on the
    field of ``(x, p)`` (``tests/test_price_of_safety.py`` holds them equal), written out here
    because the scan renormalises ``p`` after every step: the first stage is evaluated at the
    renormalised costate, which the integrator's reuse of its last stage cannot do, and the
    integrator's per-call overhead would dominate a one-step call.
    """
    k1x, k1p, _ = hamiltonian_field(system, x, p)
    k2x, k2p, _ = hamiltonian_field(system, x + 0.5 * step * k1x, p + 0.5 * step * k1p)
    k3x, k3p, _ = hamiltonian_field(system, x + 0.5 * step * k2x, p + 0.5 * step * k2p)
    k4x, k4p, _ = hamiltonian_field(system, x + step * k3x, p + step * k3p)
    return (x + step / 6 * (k1x + 2 * k2x + 2 * k3x + k4x),
            p + step / 6 * (k1p + 2 * k2p + 2 * k3p + k4p))


@torch.no_grad()
def scan_extremals(system: ControlAffineSystem, directions: torch.Tensor, horizon: float, step: float,
                   *, record: bool = False, enough: Callable[[torch.Tensor], bool] | None = None):
    """First goal entry (s) of the extremal from the start state for each costate direction.

    Batched classical RK4 with ``step`` on the state–costate system, the costate renormalised
    each step; the entry is the first node inside the goal, linearly interpolated in the goal
    event (``inf`` where none enters within ``horizon``). With ``record=True`` (one direction)
    it returns ``(entry, switch_times, torques)`` instead: the bang-bang arcs up to the entry,
    each switch located by linear interpolation of the switching function.

    The scan stops when every direction has entered, or earlier once ``enough(entry)`` holds
    after a step (the entries so far, ``inf`` for the rest). Entries are found in the order of
    their times, so a question about the fastest entries (which basins, which direction of a
    fan is fastest) has its final answer as soon as ``enough`` says so: later entries are slower.
    """
    k = directions.shape[0]
    if record and k != 1:
        raise ValueError(f"record=True follows one direction, got {k}")
    x = system.start_state(k, dtype=directions.dtype, device=directions.device)
    p = directions.clone()
    entry = torch.full((k,), math.inf, dtype=directions.dtype)
    event = system.goal_event(x)
    s_prev = hamiltonian_field(system, x, p)[2]
    low, high = system.control_low.to(x), system.control_high.to(x)
    switches, torques = [], [float(_bang(s_prev, low, high)[0, 0])]
    for i in range(int(math.ceil(horizon / step))):
        x, p = extremal_rk4_step(system, x, p, step)
        p = p / p.norm(dim=-1, keepdim=True)
        new_event = system.goal_event(x)
        hit = (new_event <= 0) & torch.isinf(entry)
        if bool(hit.any()):
            frac = (event / (event - new_event)).clamp(0, 1)  # linear in the event between the nodes
            entry = torch.where(hit, (i + frac) * step, entry)
            if bool(torch.isfinite(entry).all()) or (enough is not None and enough(entry)):
                break
        event = new_event
        if record:
            s_new = hamiltonian_field(system, x, p)[2]
            if float(s_new[0, 0]) * float(s_prev[0, 0]) < 0:
                frac = float(s_prev[0, 0] / (s_prev[0, 0] - s_new[0, 0]))
                switches.append((i + frac) * step)
                torques.append(float(_bang(s_new, low, high)[0, 0]))
            s_prev = s_new
    if record:
        return float(entry[0]), switches, torques
    return entry


def bang_bang_replay(system: ControlAffineSystem, switch_times: list[float], torques: list[float], horizon: float,
                     *, rtol: float = 1e-11, atol: float = 1e-13, max_step: float = 0.02) -> float:
    """First goal entry under the given bang-bang arcs, the state alone integrated by ``solve_ivp``
    (:func:`safe_rl.price_of_safety.time_optimal.replay_arcs`); ``inf`` if it never enters."""
    from safe_rl.price_of_safety.time_optimal import replay_arcs

    return replay_arcs(system, [0.0, *switch_times, horizon], torques, rtol=rtol, atol=atol, max_step=max_step)


def _basins(entry: np.ndarray, keep: int) -> list[int]:
    """Indices of the fastest entries, at most one per run of neighbouring directions."""
    order = np.argsort(entry)
    chosen: list[int] = []
    for i in order:
        if not np.isfinite(entry[i]) or len(chosen) >= keep:
            break
        if all(min(abs(i - j), len(entry) - abs(i - j)) > 3 for j in chosen):
            chosen.append(int(i))
    return chosen


def _neighbours(direction: torch.Tensor, spread: float, count: int) -> torch.Tensor:
    """``count`` unit directions around ``direction``: an angle grid of ``±spread`` in 2-D,
    Gaussian perturbations of size ``spread`` (the centre included) in more dimensions."""
    if direction.numel() == 2:
        psi = math.atan2(float(direction[1]), float(direction[0]))
        grid = psi + torch.linspace(-spread, spread, count, dtype=direction.dtype)
        return torch.stack((torch.cos(grid), torch.sin(grid)), -1)
    gen = torch.Generator().manual_seed(0)
    d = direction + spread * torch.randn(count, direction.numel(), generator=gen, dtype=direction.dtype)
    d[0] = direction
    return d / d.norm(dim=-1, keepdim=True)


def time_optimal_by_extremals(system: ControlAffineSystem, *, directions: int = 20000, horizon: float = 30.0,
                              step: float = 0.005, basins: int = 4, zoom: int = 64) -> ExtremalResult:
    """The global torque-bound-only minimum time from the start state (see the module docstring).

    A fan of ``directions`` costate directions is integrated with ``step``; around the
    ``basins`` fastest separate entries, two successively finer fans of ``zoom`` directions
    each, integrated with half the step, sharpen the direction; the fastest extremal's switch
    times are recorded and replayed by ``solve_ivp``.

    Args:
        system: any control-affine system with one control input.
        directions: costate directions in the fan (a grid of the circle for a 2-D state).
        horizon: the longest trajectory considered (s); choose it above a known feasible time.
        step: RK4 step of the first fan (s).
        basins: how many of the fastest separate entries are sharpened.
        zoom: directions per basin in each finer fan.
    """
    if system.control_dim != 1:
        raise ValueError(f"the extremal scan handles one control input, got {system.control_dim}")
    dirs, exhaustive = costate_directions(system.state_dim, directions)
    # (the scan ends once the fastest separate basins are known: the later entries change nothing)
    entry = scan_extremals(system, dirs, horizon, step,
                           enough=lambda e: len(_basins(e.numpy(), basins)) >= basins).numpy()
    finite = np.isfinite(entry)
    if not finite.any():
        return ExtremalResult(math.inf, [], [], [], math.inf, len(dirs), exhaustive, 0)
    picked = _basins(entry, basins)
    centres, candidates = [dirs[i] for i in picked], [float(entry[i]) for i in picked]
    # spacing of the fan: the grid step in 2-D, the typical distance between samples otherwise
    # (a 1-D costate has only the two directions ±1: nothing to sharpen)
    n = system.state_dim
    half_width = 8 * (2 * math.pi / len(dirs) if n == 2 else len(dirs) ** (-1 / max(n - 1, 1)))
    for level in (1, 2) if n > 1 else ():
        fan = torch.cat([_neighbours(c, half_width, zoom) for c in centres])
        t_fan = scan_extremals(system, fan, min(horizon, min(candidates) + 1.0), step / 2,
                               enough=lambda e: bool(torch.isfinite(e.view(-1, zoom)).any(1).all()))
        t_fan = t_fan.numpy().reshape(len(centres), zoom)
        picks = t_fan.argmin(1)
        centres = [fan[b * zoom + j] for b, j in enumerate(picks)]
        candidates = [float(t_fan[b, j]) for b, j in enumerate(picks)]
        half_width = 8 * half_width / (zoom - 1)  # four spacings of the finer fan
    b = int(np.argmin(candidates))
    best_t, best_d = candidates[b], centres[b]
    t, switches, torques = scan_extremals(system, best_d.unsqueeze(0), best_t + 1.0, step / 2, record=True)
    replayed = bang_bang_replay(system, switches, torques, best_t + 1.0)
    return ExtremalResult(end_time=float(t), costate=best_d.tolist(), switch_times=switches, torques=torques,
                          replayed_time=replayed, directions=len(dirs), exhaustive=exhaustive,
                          entered=int(finite.sum()), candidates=sorted(candidates))
