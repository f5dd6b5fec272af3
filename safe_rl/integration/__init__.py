"""Batched ODE integration over one decision interval, with goal-entry location."""

from safe_rl.integration.dopri5 import dopri5_attempt, integrate_dopri5
from safe_rl.integration.events import IntervalResult, first_crossing, hermite
from safe_rl.integration.integrator import Integrator
from safe_rl.integration.rk4 import integrate_rk4, rk4_chunk

__all__ = ["Integrator", "IntervalResult", "dopri5_attempt", "first_crossing", "hermite",
           "integrate_dopri5", "integrate_rk4", "rk4_chunk"]
