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

import functools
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
    piecewise constant): one vector-Jacobian product of the system's own ``f + g·u``
    (``torch.func.vjp``, which ``torch.compile`` traces; zero where ``ẋ`` does not depend on ``x``).
    The outputs carry autograd history only if ``x`` or ``p`` do (the scan runs under ``no_grad``).
    """
    low, high = system.control_low.to(x), system.control_high.to(x)
    if system.control_dim != 1:
        raise ValueError(f"the extremal field handles one control input, got {system.control_dim}")
    s = (p * system.g(x)[..., 0]).sum(-1, keepdim=True)  # (N, 1) switching function pᵀg
    held = _bang(s, low, high) if u is None else u

    def xdot_of(state: torch.Tensor) -> torch.Tensor:
        return system.f(state) + system.g(state)[..., 0] * held

    xdot, vjp = torch.func.vjp(xdot_of, x)
    (dh_dx,) = vjp(p)  # ∂H/∂x = (∂ẋ/∂x)ᵀ p
    return xdot, -dh_dx, s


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
                      step: float, first: tuple[torch.Tensor, torch.Tensor] | None = None
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """One classical RK4 step of the state–costate field (:func:`hamiltonian_field`).

    The same step as :func:`safe_rl.integration.rk4.integrate_rk4` with one substep on the
    field of ``(x, p)`` (``tests/test_price_of_safety.py`` holds them equal), written out here
    because the scan renormalises ``p`` after every step: the first stage is evaluated at the
    renormalised costate (``first``: that stage, already evaluated), which the integrator's reuse
    of its last stage cannot do.
    """
    k1x, k1p = first if first is not None else hamiltonian_field(system, x, p)[:2]
    k2x, k2p, _ = hamiltonian_field(system, x + 0.5 * step * k1x, p + 0.5 * step * k1p)
    k3x, k3p, _ = hamiltonian_field(system, x + 0.5 * step * k2x, p + 0.5 * step * k2p)
    k4x, k4p, _ = hamiltonian_field(system, x + step * k3x, p + step * k3p)
    return (x + step / 6 * (k1x + 2 * k2x + 2 * k3x + k4x),
            p + step / 6 * (k1p + 2 * k2p + 2 * k3p + k4p))


def extremal_advance(system: ControlAffineSystem, step: float, x: torch.Tensor, p: torch.Tensor,
                     k1x: torch.Tensor, k1p: torch.Tensor):
    """One node of the scan: the RK4 step from ``(x, p)`` (first stage ``(k1x, k1p)``), the costate
    renormalised, and at the new node its field (the next step's first stage), switching function
    and goal event: ``(x, p, k1x, k1p, s, event)``. Pure tensors, so it compiles as one graph."""
    x, p = extremal_rk4_step(system, x, p, step, (k1x, k1p))
    p = p / p.norm(dim=-1, keepdim=True)
    k1x, k1p, s = hamiltonian_field(system, x, p)
    return x, p, k1x, k1p, s, system.goal_event(x)


#: lane-steps of a scan from which :func:`scan_extremals` compiles its node by default (the
#: compile, seconds once, is repaid many times over; smaller scans run eagerly)
COMPILE_LANE_STEPS = 10_000_000


def _compiles(lanes: int, horizon: float, step: float) -> bool:
    """Whether a scan of ``lanes`` directions over ``horizon`` compiles its node by default."""
    return lanes * math.ceil(horizon / step) >= COMPILE_LANE_STEPS


@dataclass
class Switching:
    """The switching function ``pᵀg`` of every lane of a recorded scan at each of its nodes."""

    values: torch.Tensor  # (N, nodes): node 0 is the start
    entered_at: torch.Tensor  # (N,) the step in which each lane entered the goal (-1: not within the scan)
    step: float
    low: float
    high: float

    def arcs(self, lane: int) -> tuple[list[float], list[float]]:
        """``(switch_times, torques)`` of ``lane``'s bang-bang control up to its goal entry: each
        sign change of ``pᵀg`` between two nodes located by linear interpolation, the torque
        after it the one that minimises ``pᵀg·u`` there."""
        last = int(self.entered_at[lane])
        s = self.values[lane, : (last + 1 if last >= 0 else self.values.shape[1])].tolist()
        torques = [self.low if s[0] > 0 else self.high]
        switches = []
        for i in range(len(s) - 1):
            if s[i + 1] * s[i] < 0:
                switches.append((i + s[i] / (s[i] - s[i + 1])) * self.step)
                torques.append(self.low if s[i + 1] > 0 else self.high)
        return switches, torques


@torch.no_grad()
def scan_extremals(system: ControlAffineSystem, directions: torch.Tensor, horizon: float, step: float,
                   *, record: bool = False, enough: Callable[[torch.Tensor], bool] | None = None,
                   compile: bool | None = None):
    """First goal entry (s) of the extremal from the start state for each costate direction.

    Batched classical RK4 with ``step`` on the state–costate system, the costate renormalised
    each step (:func:`extremal_advance`); the entry is the first node inside the goal, linearly
    interpolated in the goal event (``inf`` where none enters within ``horizon``). With
    ``record=True`` it returns ``(entry, switching)`` instead: :class:`Switching` holds each
    lane's switching function at every node, from which :meth:`Switching.arcs` gives a lane's
    bang-bang arcs up to its entry.

    The scan stops when every direction has entered, or earlier once ``enough(entry)`` holds
    after a step (the entries so far, ``inf`` for the rest). Entries are found in the order of
    their times, so a question about the fastest entries (which basins, which direction of a
    fan is fastest) has its final answer as soon as ``enough`` says so: later entries are slower.

    ``compile``: run :func:`extremal_advance` under ``torch.compile`` (one graph for every fan
    size); ``None``: from :data:`COMPILE_LANE_STEPS` lane-steps on.
    """
    k = directions.shape[0]
    steps = int(math.ceil(horizon / step))
    if compile is None:
        compile = _compiles(k, horizon, step)
    advance = functools.partial(extremal_advance, system)
    if compile:
        advance = torch.compile(advance, dynamic=True)
    x = system.start_state(k, dtype=directions.dtype, device=directions.device)
    p = directions.clone()
    entry = torch.full((k,), math.inf, dtype=directions.dtype)
    entered_at = torch.full((k,), -1, dtype=torch.int64)
    event = system.goal_event(x)
    k1x, k1p, s = hamiltonian_field(system, x, p)
    history = [s] if record else None
    for i in range(steps):
        x, p, k1x, k1p, s, new_event = advance(step, x, p, k1x, k1p)
        hit = (new_event <= 0) & torch.isinf(entry)
        if record:
            history.append(s)
        if bool(hit.any()):
            frac = (event / (event - new_event)).clamp(0, 1)  # linear in the event between the nodes
            entry = torch.where(hit, (i + frac) * step, entry)
            entered_at = torch.where(hit, i, entered_at)
            if bool(torch.isfinite(entry).all()) or (enough is not None and enough(entry)):
                break
        event = new_event
    if record:
        low, high = (float(b.reshape(-1)[0]) for b in (system.control_low, system.control_high))
        return entry, Switching(torch.cat(history, -1), entered_at, step, low, high)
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
                              step: float = 0.005, basins: int = 4, zoom: int = 64,
                              compile: bool | None = None) -> ExtremalResult:
    """The global torque-bound-only minimum time from the start state (see the module docstring).

    A fan of ``directions`` costate directions is integrated with ``step``; around the
    ``basins`` fastest separate entries, two successively finer fans of ``zoom`` directions
    each, integrated with half the step, sharpen the direction; the fastest extremal's switch
    times (recorded in the finest fan) are replayed by ``solve_ivp``.

    Args:
        system: any control-affine system with one control input.
        directions: costate directions in the fan (a grid of the circle for a 2-D state).
        horizon: the longest trajectory considered (s); choose it above a known feasible time.
        step: RK4 step of the first fan (s).
        basins: how many of the fastest separate entries are sharpened.
        zoom: directions per basin in each finer fan.
        compile: compile the scan's node (:func:`scan_extremals`; ``None``: for a large first fan,
            and then for the finer fans too, which reuse its graph).
    """
    if system.control_dim != 1:
        raise ValueError(f"the extremal scan handles one control input, got {system.control_dim}")
    dirs, exhaustive = costate_directions(system.state_dim, directions)
    if compile is None:
        compile = _compiles(len(dirs), horizon, step)
    # (the scan ends once the fastest separate basins are known: the later entries change nothing)
    entry = scan_extremals(system, dirs, horizon, step, compile=compile,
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
    finest = None  # the finest fan, its switching function recorded
    for level in (1, 2) if n > 1 else ():
        fan = torch.cat([_neighbours(c, half_width, zoom) for c in centres])
        # the finest fan records the switching function: the fastest extremal's arcs come from it
        scanned = scan_extremals(system, fan, min(horizon, min(candidates) + 1.0), step / 2, record=level == 2,
                                 compile=compile, enough=lambda e: bool(torch.isfinite(e.view(-1, zoom)).any(1).all()))
        t_fan, switching = scanned if level == 2 else (scanned, None)
        t_fan = t_fan.numpy().reshape(len(centres), zoom)
        picks = t_fan.argmin(1)
        centres = [fan[b * zoom + j] for b, j in enumerate(picks)]
        candidates = [float(t_fan[b, j]) for b, j in enumerate(picks)]
        finest = (switching, [b * zoom + j for b, j in enumerate(picks)]) if level == 2 else None
        half_width = 8 * half_width / (zoom - 1)  # four spacings of the finer fan
    b = int(np.argmin(candidates))
    best_t, best_d = candidates[b], centres[b]
    if finest is None:  # no finer fan (a 1-D costate): the fastest direction alone, at the finer step
        entry, switching = scan_extremals(system, best_d.unsqueeze(0), best_t + 1.0, step / 2, record=True)
        best_t, lane = float(entry[0]), 0
    else:
        switching, lanes = finest
        lane = lanes[b]
    switches, torques = switching.arcs(lane)
    replayed = bang_bang_replay(system, switches, torques, best_t + 1.0)
    return ExtremalResult(end_time=float(best_t), costate=best_d.tolist(), switch_times=switches, torques=torques,
                          replayed_time=replayed, directions=len(dirs), exhaustive=exhaustive,
                          entered=int(finite.sum()), candidates=sorted(candidates))
