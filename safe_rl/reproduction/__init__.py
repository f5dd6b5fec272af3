"""The paper's reproduction: run a suite of experiments, write Table 1 and Figures 2–4."""

from safe_rl.reproduction.reproduce import reproduce

__all__ = ["reproduce"]
