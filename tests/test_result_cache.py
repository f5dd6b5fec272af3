"""The price-of-safety cache cannot serve stale rows: each input a row ran through is in its key."""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import pytest
import torch

import safe_rl
from safe_rl.price_of_safety import result_cache
from safe_rl.integration.integrator import IntegratorConfig
from safe_rl.price_of_safety.result_cache import ResultCache, computation_key, describe
from safe_rl.systems import Pendulum as BuiltinPendulum
from test_custom_system import Cart1D

MODULES = ["safe_rl.price_of_safety"]
PACKAGE = Path(safe_rl.__file__).parent


class Pendulum(BuiltinPendulum):
    """The built-in pendulum under its own name, in another module: different code, same parameters."""

    def controller(self, x, w):
        return -super().controller(x, w)


class Unparameterised(Cart1D):
    """A system with no ``.params``: its constructor argument lives in a plain attribute."""

    def __init__(self, gain: float = 1.0, helper=None) -> None:
        self.gain = gain
        self.table = torch.tensor([gain, 2 * gain], dtype=torch.float64)
        if helper is not None:
            self.helper = helper

    def controller(self, x, w):
        return (-self.gain * w * x).clamp(-1.0, 1.0)


def _computed_again(tmp_path, first: dict | None, second: dict | None) -> bool:
    """Whether a row stored under ``first`` is computed again when asked for under ``second``."""
    cache = ResultCache("rows", root=tmp_path)
    calls = []
    cache.get_or_compute(first, lambda: calls.append(1) or {"end_time": 16.6})
    cache.get_or_compute(second, lambda: calls.append(1) or {"end_time": 16.6})
    return len(calls) == 2


def _key(system=None, **settings) -> dict | None:
    settings.setdefault("integrator", IntegratorConfig(method="rk4", substeps=40, chunk=40, native=True))
    return computation_key("family", system if system is not None else BuiltinPendulum(), modules=MODULES,
                           values=17, **settings)


def test_nothing_changed_is_a_hit(tmp_path):
    assert _key() == _key()  # two systems built alike, two configs alike: one key
    assert not _computed_again(tmp_path, _key(), _key())


@pytest.mark.parametrize("change", [
    pytest.param(lambda: _key(BuiltinPendulum(u_max=0.3)), id="system parameter"),
    pytest.param(lambda: _key(BuiltinPendulum(damping=1e-12)), id="system parameter, tiny"),
    pytest.param(lambda: _key(Pendulum()), id="system class of the same name and parameters"),
    pytest.param(lambda: _key(integrator=IntegratorConfig(method="rk4", substeps=80, chunk=40, native=True)),
                 id="integrator substeps"),
    pytest.param(lambda: _key(integrator=IntegratorConfig(method="rk4", substeps=40, chunk=40, native=False)),
                 id="integrator native"),
    pytest.param(lambda: _key(integrator=IntegratorConfig()), id="integrator method"),
    pytest.param(lambda: computation_key("family", BuiltinPendulum(), modules=MODULES, values=9,
                                         integrator=IntegratorConfig(method="rk4", substeps=40, chunk=40,
                                                                     native=True)), id="row setting"),
])
def test_each_input_changed_is_a_miss(tmp_path, change):
    assert _computed_again(tmp_path, _key(), change())


@pytest.mark.parametrize("relative", [
    "price_of_safety/extremals.py",  # what a row computes with
    "price_of_safety/safe_family.py",
    "envs/clf_env.py",  # the env, transforms and integrator the rollout runs through
    "transforms/lyapunov_constraint.py",
    "integration/rk4.py",
    "systems/pendulum.py",  # the system's own class, and its base
    "systems/base.py",
    "integration/native/rk4_interval.c",  # the C the native interval compiles
    "systems/pendulum_native.c",
])
def test_a_changed_source_file_is_a_miss(tmp_path, monkeypatch, relative):
    before = _key()
    target = (PACKAGE / relative).resolve()
    assert target.is_file()
    real = result_cache._read_source
    monkeypatch.setattr(result_cache, "_read_source",
                        lambda path: real(path) + (b"\n# edited\n" if path.resolve() == target else b""))
    assert _computed_again(tmp_path, before, _key())


def test_a_source_no_row_runs_is_not_in_the_key(monkeypatch):
    before = _key()
    real = result_cache._read_source
    cli = (PACKAGE / "cli.py").resolve()
    monkeypatch.setattr(result_cache, "_read_source",
                        lambda path: real(path) + (b"\n# edited\n" if path.resolve() == cli else b""))
    assert _key() == before


def test_the_package_and_its_dependencies_versions_are_in_the_key(tmp_path, monkeypatch):
    before = _key()
    monkeypatch.setattr(safe_rl, "__version__", safe_rl.__version__ + ".post1")
    assert _computed_again(tmp_path, before, _key())
    monkeypatch.undo()
    monkeypatch.setattr(result_cache, "DEPENDENCIES", (*result_cache.DEPENDENCIES, "pytest"))
    assert _key()["versions"]["pytest"] == pytest.__version__


def test_a_system_without_params_is_keyed_by_its_state(tmp_path):
    one, two = Unparameterised(1.0), Unparameterised(2.0)
    assert not hasattr(one, "params")
    assert _key(one) == _key(Unparameterised(1.0))
    assert _computed_again(tmp_path, _key(one), _key(two))  # one key per constructor argument
    table = Unparameterised(1.0)
    table.table[1] = 3.0  # state that is not a constructor argument counts too
    assert _key(table) != _key(one)


def test_a_system_holding_what_cannot_be_described_is_never_cached(tmp_path, caplog):
    system = Unparameterised(1.0, helper=lambda x: x)  # a function: its repr shows an address, not its code
    with caplog.at_level(logging.WARNING, logger="safe_rl.price_of_safety.result_cache"):
        assert _key(system) is None
    assert "system.helper: a value of type function has no canonical description" in caplog.text
    cache = ResultCache("rows", root=tmp_path)
    calls = []
    for _ in range(2):
        assert cache.get_or_compute(None, lambda: calls.append(1) or 1.0) == 1.0
    assert len(calls) == 2 and not cache.folder.exists()  # computed each time, nothing stored


def test_descriptions_are_exact():
    blobs = [json.dumps(describe(v)) for v in (1, 1.0, True, "1", 0.1 + 0.2, 0.3, None)]
    assert len(set(blobs)) == len(blobs)
    assert describe((1, 2)) == describe([1, 2]) and describe({"a": 1, "b": 2}) == describe({"b": 2, "a": 1})
    t = torch.tensor([1.0, 2.0], dtype=torch.float64)
    assert describe(t) != describe(t.float()) and describe(t) != describe(t + 1e-15)
    assert describe(t) == describe(t.clone())
    with pytest.raises(result_cache.Undescribable, match="settings.f: a value of type object has no canonical"):
        describe(object(), "settings.f")


def test_cache_keys_must_be_json_data(tmp_path):
    cache = ResultCache("rows", root=tmp_path)
    with pytest.raises(ValueError, match="a cache key must be JSON data"):
        cache.get({"system": BuiltinPendulum()})  # its str() would hide its parameters


def test_special_files_as_entries_are_ignored_without_reading(tmp_path, caplog):
    cache = ResultCache("rows", root=tmp_path)
    cache.put({"a": 1}, 2.0)
    path = cache.path({"a": 1})
    path.unlink()
    os.mkfifo(path)  # opened for reading, it would block
    with caplog.at_level(logging.WARNING, logger="safe_rl.price_of_safety.result_cache"):
        assert cache.get({"a": 1}) is None
    assert "not a regular file" in caplog.text
    path.unlink()
    other = tmp_path / "elsewhere.json"
    other.write_text('{"key": "x", "value": 1}')
    path.symlink_to(other)
    assert cache.get({"a": 1}) is None
    assert cache.get_or_compute({"a": 1}, lambda: 3.0) == 3.0 and path.is_file() and not path.is_symlink()
