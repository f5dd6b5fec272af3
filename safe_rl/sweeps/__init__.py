"""Sweeps over any config key, trained on Ray: ``safe-rl sweep SWEEP.yaml --out DIR``."""

from safe_rl.sweeps.run import run_sweep
from safe_rl.sweeps.spec import Sweep, SweepPoint, load_sweep

__all__ = ["Sweep", "SweepPoint", "load_sweep", "run_sweep"]
