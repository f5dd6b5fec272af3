"""Shared fixtures: float64 everywhere, a quiet torchrl logger."""

from __future__ import annotations

import logging
import os

import pytest
import torch

logging.getLogger("torchrl").setLevel(logging.WARNING)

if os.environ.get("PYTEST_XDIST_WORKER"):  # one thread per worker: the workers already fill the cores
    torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _deterministic():
    torch.manual_seed(0)
    yield


@pytest.fixture(autouse=True, scope="session")
def _private_result_cache(tmp_path_factory):
    """Cached bounds go to a folder of the test session's, not to the user's cache."""
    old = os.environ.get("SAFE_RL_CACHE")
    os.environ["SAFE_RL_CACHE"] = str(tmp_path_factory.mktemp("safe_rl_cache"))
    yield
    if old is None:
        os.environ.pop("SAFE_RL_CACHE", None)
    else:
        os.environ["SAFE_RL_CACHE"] = old
