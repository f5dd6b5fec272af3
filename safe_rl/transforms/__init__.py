"""Composable TorchRL transforms that keep every step of a CLF-constrained env safe."""

from safe_rl.transforms.clf_filter import FILTER_KEYS, CLFSafetyFilter
from safe_rl.transforms.discrete_parameter import DiscreteParameter
from safe_rl.transforms.lyapunov_constraint import AUDIT_KEYS, LyapunovConstraint, sanitize_param, uncovered_step

__all__ = ["AUDIT_KEYS", "FILTER_KEYS", "CLFSafetyFilter", "DiscreteParameter", "LyapunovConstraint", "sanitize_param",
           "uncovered_step"]
