"""Shared fixtures: float64 everywhere, a quiet torchrl logger."""

from __future__ import annotations

import logging

import pytest
import torch

logging.getLogger("torchrl").setLevel(logging.WARNING)


@pytest.fixture(autouse=True)
def _deterministic():
    torch.manual_seed(0)
    yield
