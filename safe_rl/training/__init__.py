"""Configs and the shared training loop."""

from safe_rl.training.config import (ConfigError, ExperimentConfig, SuiteConfig, load_experiment,
                                     load_suite)
from safe_rl.training.loop import NonFiniteStateError, TrainResult, train, train_lanes
from safe_rl.training.records import TrialRecords

__all__ = ["ConfigError", "ExperimentConfig", "NonFiniteStateError", "SuiteConfig", "TrainResult", "TrialRecords", "load_experiment",
           "load_suite", "train", "train_lanes"]
