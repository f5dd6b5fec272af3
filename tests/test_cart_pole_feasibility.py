"""The cart-pole's force-bound proof: interval enclosures, the proof itself, and sampling around it."""

from __future__ import annotations

import math

import pytest
import torch

from safe_rl import make_env
from safe_rl.systems import CartPole
from safe_rl.systems import interval_arithmetic as intervals
from safe_rl.systems.cart_pole_feasibility import certify_descent_feasible, enclosing_box
from safe_rl.systems.interval_arithmetic import Interval


def _random_intervals(n: int, gen: torch.Generator, scale: float = 10.0) -> tuple[Interval, torch.Tensor]:
    """Random intervals and a random point inside each."""
    a, b = (scale * (2 * torch.rand(n, generator=gen, dtype=torch.float64) - 1) for _ in range(2))
    lo, hi = torch.minimum(a, b), torch.maximum(a, b)
    point = lo + (hi - lo) * torch.rand(n, generator=gen, dtype=torch.float64)
    return Interval(lo, hi), point


def test_every_interval_operation_encloses_its_value_at_sampled_points():
    gen = torch.Generator().manual_seed(0)
    x, px = _random_intervals(200_000, gen)
    y, py = _random_intervals(200_000, gen)
    positive = Interval(y.lo.abs() + 0.1, y.hi.abs() + y.lo.abs() + 0.2)
    pp = positive.lo + (positive.hi - positive.lo) * torch.rand(len(px), generator=gen, dtype=torch.float64)
    cases = [(x + y, px + py), (x - y, px - py), (x * y, px * py), (x * -2.5, px * -2.5), (3.0 - x, 3.0 - px),
             (x.square(), px * px), (positive.reciprocal(), 1 / pp), (intervals.sin(x), torch.sin(px)),
             (intervals.cos(x), torch.cos(px))]
    for enclosure, value in cases:
        assert (enclosure.lo <= value).all() and (value <= enclosure.hi).all()
    # sin over an interval holding a peak reaches exactly 1; a narrow one is tight
    wide = intervals.sin(Interval(torch.tensor([1.0]), torch.tensor([2.0])))
    assert wide.hi.item() == 1.0 and wide.lo.item() == pytest.approx(math.sin(1.0))
    with pytest.raises(ValueError, match="positive"):
        Interval(torch.tensor([-1.0]), torch.tensor([1.0])).reciprocal()


def test_the_default_force_bound_is_proved_and_twenty_newtons_is_refuted():
    cp = CartPole()
    assert cp.certificate.proved and cp.certificate.force == 25.0
    assert 22.5 < cp.certificate.largest_need < 25.0
    refuted = certify_descent_feasible(cp, force=20.0)
    assert not refuted.proved and refuted.counterexample is not None
    x = torch.tensor([refuted.counterexample], dtype=torch.float64)
    assert cp.lyapunov(x).item() <= refuted.level  # inside the level set …
    weak = CartPole.__new__(CartPole)  # … and with ±20 N no force keeps L from rising there
    weak.__dict__.update(cp.__dict__, params=cp.params.__class__(**{**cp.params.__dict__, "force_max": 20.0}))
    assert not bool(weak.descent_feasible(x).all())
    with pytest.raises(ValueError, match=r"force_max = 20.0 N cannot be proved.*raise force_max"):
        CartPole(force_max=20.0)
    assert not certify_descent_feasible(cp, force=22.6, max_boxes=1000).proved  # the work bound: undecided


def test_the_enclosing_box_holds_the_level_set_and_the_force_suffices_at_every_sampled_state():
    """Sampled far beyond the box (|θ̇| to 25): every state with L ≤ L(start) lies in it and is feasible."""
    cp = CartPole()
    level = cp.certified_level
    low, high = enclosing_box(cp, level)
    gen = torch.Generator().manual_seed(3)
    wide = torch.tensor([1.5, 2.5, math.pi, 25.0], dtype=torch.float64)
    inside = []
    for _ in range(10):
        x = wide * (2 * torch.rand(400_000, 4, generator=gen, dtype=torch.float64) - 1)
        inside.append(x[cp.lyapunov(x) <= level])
    x = torch.cat(inside)
    assert len(x) > 50_000
    assert ((x >= low) & (x <= high)).all()
    assert bool(cp.descent_feasible(x).all())
    # the worst sampled state needs more than the old 20 N, less than the proved 25 N
    pos, v, th, om = x.unbind(-1)
    a, b, *_ = cp._affine_terms(pos, v, th, om)
    need = (torch.sign(v) * a / b).max().item()
    assert 20.0 < need <= cp.certificate.largest_need + 1e-6


def test_the_audit_flags_a_step_from_outside_the_certified_set():
    env = make_env("cart_pole", num_envs=3)
    td = env.reset()
    assert not td["outside_certified_set"].any()
    x = env.base_env.system.start_state(3)
    x[1, 1] = 3.0  # fast cart: L above L(start)
    x[2, 0] = math.nan
    td["observation"] = x
    td["action"] = torch.full((3, 1), 1.0, dtype=torch.float64)
    nxt = env.step(td)["next"]
    assert nxt["outside_certified_set"].squeeze(-1).tolist() == [False, True, True]
    assert nxt["lyapunov_violation"].squeeze(-1).tolist()[2]  # the NaN state fails closed too
