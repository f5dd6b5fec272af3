"""Shared fixtures: float64 everywhere, a quiet torchrl logger."""

from __future__ import annotations

import atexit
import logging
import os
import shutil
import tempfile

import pytest
import torch

logging.getLogger("torchrl").setLevel(logging.WARNING)

# compiled graphs go to a cache of this test process's own, removed at exit: the suite then
# compiles what this code produces, never a kernel another process left half-written in the
# shared ``/tmp/torchinductor_<user>`` (seen: a C++ compile error from such a cache)
if "TORCHINDUCTOR_CACHE_DIR" not in os.environ:
    _inductor_cache = tempfile.mkdtemp(prefix="safe_rl_test_inductor_")
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = _inductor_cache
    atexit.register(shutil.rmtree, _inductor_cache, True)

if os.environ.get("PYTEST_XDIST_WORKER"):  # one thread per worker: the workers already fill the cores
    torch.set_num_threads(1)


def pytest_addoption(parser):
    parser.addoption("--long", action="store_true",
                     help="run only the checks marked long (minutes each; neither test command runs them)")


def pytest_collection_modifyitems(config, items):
    """``long`` checks run only with ``--long`` (then nothing else runs)."""
    long_only = config.getoption("--long")
    skip = pytest.mark.skip(reason="a long check: bash scripts/test.sh --long")
    kept = []
    for item in items:
        is_long = "long" in item.keywords
        if long_only and not is_long:
            continue
        if is_long and not long_only:
            item.add_marker(skip)
        kept.append(item)
    items[:] = kept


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


@pytest.fixture(autouse=True)
def _no_ray_left_running():
    """A test that started Ray in this process (through the API, not the CLI, which disconnects
    itself) shuts it down after: a Ray left running prints its own late lines into the next test."""
    yield
    import sys

    ray = sys.modules.get("ray")
    if ray is not None and ray.is_initialized():
        ray.shutdown()
