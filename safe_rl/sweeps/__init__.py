"""Sweeps over any config key, trained on Ray: ``safe-rl sweep SWEEP.yaml --out DIR``.

A sweep file lists its points (``vary``, ``grid``, ``points``, ``random``: :mod:`~safe_rl.sweeps.spec`,
:mod:`~safe_rl.sweeps.run`), or has Ray Tune search for them (``search:``:
:mod:`~safe_rl.sweeps.search_spec`, :mod:`~safe_rl.sweeps.search`).
"""

from safe_rl.sweeps.run import run_sweep
from safe_rl.sweeps.search import run_search
from safe_rl.sweeps.search_spec import SearchSpec, load_search
from safe_rl.sweeps.spec import Sweep, SweepPoint, load_sweep

__all__ = ["SearchSpec", "Sweep", "SweepPoint", "load_search", "load_sweep", "run_search", "run_sweep"]
