"""The price of safety: how much slower the safe controllers are than anything the torque allows.

What it owns:

* :mod:`~safe_rl.price_of_safety.table` — the rows of ``safe-rl bound`` and of Table 1's last
  rows (:func:`price_of_safety`; :class:`PriceOfSafety` the same in stages), each under a
  time budget, cached;
* :mod:`~safe_rl.price_of_safety.bounds` — closed forms (the energy bound, the double
  integrator's minimum time) and the best constant parameter;
* :mod:`~safe_rl.price_of_safety.extremals` — the global time optimum by a scan of Pontryagin
  extremals;
* :mod:`~safe_rl.price_of_safety.time_optimal` — the cross-check by multiple shooting and the
  optimum with the torque held per decision;
* :mod:`~safe_rl.price_of_safety.safe_family` — the fastest policy of the safe family (``w``
  chosen per decision), the ceiling for every learner;
* :mod:`~safe_rl.price_of_safety.result_cache` — the cache of those rows, keyed by everything
  they executed.
"""

from safe_rl.price_of_safety.table import PriceOfSafety, price_of_safety

__all__ = ["PriceOfSafety", "price_of_safety"]
