"""The native (C) RK4 interval against the torch RK4, scipy, and its fallbacks."""

from __future__ import annotations

import logging
import math
import os
import stat

import pytest
import torch

import reference
from safe_rl import make_env
from safe_rl.integration import Integrator
from safe_rl.integration import native as native_mod
from safe_rl.integration.integrator import IntegratorConfig
from safe_rl.integration.native import NativeDopri5, NativeRK4, NativeUnavailable
from safe_rl.systems import Pendulum

U_MAX = 0.225


def _integrators(p: Pendulum, substeps: int = 40):
    def make(native: bool) -> Integrator:
        cfg = IntegratorConfig(method="rk4", substeps=substeps, chunk=10, native=native)
        return Integrator(p.closed_loop_prepared, p.goal_event, 0.25, cfg, prepare=p.prepare_param,
                          rhs_columns=p.closed_loop_columns, event_columns=p.goal_event_columns,
                          native=p.native_system())
    torch_rk4, c_rk4 = make(False), make(True)
    assert torch_rk4.native is None and c_rk4.native is not None
    return torch_rk4, c_rk4


def _lanes(n: int, seed: int):
    gen = torch.Generator().manual_seed(seed)
    x = torch.stack([torch.rand(n, generator=gen, dtype=torch.float64) * 2 * math.pi - math.pi,
                     torch.rand(n, generator=gen, dtype=torch.float64) * 6 - 3], -1)
    x[: n // 10] = torch.randn(n // 10, 2, generator=gen, dtype=torch.float64) * 0.03  # near the goal
    x[0] = torch.tensor([0.004, 0.0], dtype=torch.float64)  # starts inside it
    w = (torch.rand(n, 1, generator=gen, dtype=torch.float64) * 1.95 + 0.05) * U_MAX
    return x, w


@pytest.mark.parametrize("params", [{}, {"taper": False}, {"damping": 0.02}], ids=["paper", "hard-switch", "damped"])
def test_native_equals_torch_rk4_to_rounding(params):
    """Same steps, same entry detection and refinement: states and entry times agree to 1e-13."""
    p = Pendulum(**params)
    torch_rk4, c_rk4 = _integrators(p)
    x, w = _lanes(3000, seed=len(params))
    a, b = torch_rk4(x, w), c_rk4(x, w)
    assert 5 <= int(a.hit.sum()) < 3000 and bool(b.hit[0]) and float(b.hit_time[0]) == 0.0
    assert torch.equal(a.hit, b.hit)
    assert torch.allclose(a.x, b.x, atol=1e-13, rtol=0)
    assert torch.allclose(a.hit_time, b.hit_time, atol=1e-13, rtol=0)
    # most lanes are bitwise equal: the differences are single roundings of sin/cos
    assert float((a.x == b.x).all(-1).double().mean()) > 0.9


@pytest.mark.parametrize("tolerances", [(1e-6, 1e-9), (1e-3, 1e-6)], ids=["default", "matlab"])
@pytest.mark.parametrize("params", [{}, {"taper": False}], ids=["paper", "hard-switch"])
def test_native_dopri5_equals_torch_dopri5_to_rounding(params, tolerances):
    """Lane by lane the batched torch Dormand-Prince: the same steps, accepts, entries."""
    p = Pendulum(**params)
    rtol, atol = tolerances

    def make(native: bool) -> Integrator:
        return Integrator(p.closed_loop_prepared, p.goal_event, 0.25,
                          IntegratorConfig(method="dopri5", rtol=rtol, atol=atol, native=native),
                          prepare=p.prepare_param, native=p.native_system())
    torch_dp, c_dp = make(False), make(True)
    assert torch_dp.backend == "eager-dopri5" and c_dp.backend == "native-dopri5"
    x, w = _lanes(1500, seed=7 + len(params))
    a, b = torch_dp(x, w), c_dp(x, w)
    assert 5 <= int(a.hit.sum()) < 1500 and bool(b.hit[0]) and float(b.hit_time[0]) == 0.0
    assert torch.equal(a.hit, b.hit) and a.attempts == b.attempts
    assert torch.allclose(a.x, b.x, atol=1e-12, rtol=0)
    assert torch.allclose(a.hit_time, b.hit_time, atol=1e-12, rtol=0)
    # a non-finite state ends NaN at once, in both
    bad = torch.tensor([[math.nan, 0.0], [0.0, math.inf], [-math.inf, 0.0], [3.0, 0.0]], dtype=torch.float64)
    a, b = torch_dp(bad, w[:4]), c_dp(bad, w[:4])
    for r in (a, b):
        assert torch.isnan(r.x[:3]).all() and torch.isfinite(r.x[3]).all() and not r.hit[:3].any()
    assert a.attempts == b.attempts < 100
    assert torch.allclose(a.x[3], b.x[3], atol=1e-12, rtol=0)


def test_native_end_times_agree_with_scipy():
    p = Pendulum()
    _, c_rk4 = _integrators(p)
    fractions = (0.1, 0.5, 1.0, 2.0)
    w = torch.tensor(fractions, dtype=torch.float64).unsqueeze(-1) * U_MAX
    n = len(fractions)
    x, t = p.start_state(n), 0.0
    end = torch.full((n,), math.nan, dtype=torch.float64)
    while torch.isnan(end).any():
        assert t < 400, "a lane did not reach the goal"
        r = c_rk4(x, w)
        end = torch.where(torch.isnan(end) & r.hit, t + r.hit_time, end)
        x = torch.where(torch.isnan(end).unsqueeze(-1), p.wrap(r.x), p.start_state(n))
        t += 0.25
    for f, ours in zip(fractions, end.tolist()):
        exact = reference.constant_w_end_time(f * U_MAX, rtol=1e-9, atol=1e-11)
        assert abs(ours - exact) < 0.01, f"w = {f}·u_max: native {ours:.5f} s, scipy {exact:.5f} s"


def test_native_env_steps_like_the_torch_env():
    """The whole env (transform, wrap, time, done flags) on the native path, 30 steps."""
    cfgs = [IntegratorConfig(method="rk4", native=n) for n in (False, True)]
    envs = [make_env("pendulum", num_envs=6, integrator=c) for c in cfgs]
    assert envs[0].base_env.integrator.native is None and envs[1].base_env.integrator.native is not None
    tds = [e.reset() for e in envs]
    w = torch.linspace(0.0, 0.5, 6, dtype=torch.float64).unsqueeze(-1)
    for _ in range(30):
        outs = [e.step(td.set("action", w.clone()))["next"] for e, td in zip(envs, tds)]
        for key in ("observation", "time", "lyapunov"):
            assert torch.allclose(outs[0][key], outs[1][key], atol=1e-12, rtol=0), key
        for key in ("done", "lyapunov_violation", "action_corrected"):
            assert torch.equal(outs[0][key], outs[1][key]), key
        tds = [o.exclude("reward", "done", "terminated", "truncated") for o in outs]


def test_systems_without_native_code_fall_back_with_a_warning(caplog):
    with caplog.at_level(logging.WARNING):
        env = make_env("double_integrator", num_envs=2, integrator=IntegratorConfig(method="rk4", native=True))
    assert env.base_env.integrator.native is None and env.base_env.integrator.backend == "eager-rk4"
    assert "no native closed loop" in caplog.text
    env.rollout(3)


def test_a_failed_build_falls_back_and_names_the_compiler(monkeypatch, tmp_path, caplog):
    monkeypatch.setenv("SAFE_RL_NATIVE_CACHE", str(tmp_path))
    monkeypatch.setenv("CC", "false")  # a "compiler" that always fails
    native_mod.build.cache_clear()
    try:
        p = Pendulum()
        with pytest.raises(NativeUnavailable, match="false failed"):
            NativeRK4(p.native_system(), 0.25, 40)
        with caplog.at_level(logging.WARNING):
            integ = Integrator(p.closed_loop_prepared, p.goal_event, 0.25,
                               IntegratorConfig(method="rk4", native=True), prepare=p.prepare_param,
                               native=p.native_system())
        assert integ.native is None and "it is unavailable" in caplog.text and integ.backend == "eager-rk4"
        assert list(tmp_path.iterdir()) == []  # nothing half-written left behind
    finally:
        native_mod.build.cache_clear()


def test_library_is_cached_under_the_cache_folder(monkeypatch, tmp_path):
    monkeypatch.setenv("SAFE_RL_NATIVE_CACHE", str(tmp_path))
    native_mod.build.cache_clear()
    try:
        p = Pendulum()
        NativeRK4(p.native_system(), 0.25, 40)
        libs = list(tmp_path.glob("rk4_*.so"))
        assert len(libs) == 1
        stamp = libs[0].stat().st_mtime_ns
        native_mod.build.cache_clear()
        NativeRK4(p.native_system(), 0.25, 40)  # found on disk, not rebuilt
        assert libs[0].stat().st_mtime_ns == stamp
    finally:
        native_mod.build.cache_clear()


def test_bad_inputs_are_refused():
    p = Pendulum()
    step = NativeRK4(p.native_system(), 0.25, 40)
    with pytest.raises(ValueError, match="expected x"):
        step(torch.zeros(3, 3, dtype=torch.float64), torch.zeros(3, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="substeps"):
        NativeRK4(p.native_system(), 0.25, 0)
    with pytest.raises(ValueError, match="expected x"):
        NativeDopri5(p.native_system(), 0.25, rtol=1e-6, atol=1e-9)(torch.zeros(3, 1, dtype=torch.float64),
                                                                    torch.zeros(3, 3, dtype=torch.float64))


def test_an_unwritable_cache_folder_falls_back_to_a_temporary_one(monkeypatch, tmp_path):
    blocked = tmp_path / "file"
    blocked.write_text("not a folder")
    monkeypatch.setenv("SAFE_RL_NATIVE_CACHE", str(blocked / "cache"))  # mkdir fails: a file is in the way
    native_mod.build.cache_clear()
    try:
        p = Pendulum()
        step = NativeRK4(p.native_system(), 0.25, 40)
        w = torch.full((2, 1), 0.225, dtype=torch.float64)
        assert step(p.start_state(2), p.prepare_param(w)).x.shape == (2, 2)
    finally:
        native_mod.build.cache_clear()


def _built_lib(tmp_path):
    p = Pendulum()
    NativeRK4(p.native_system(), 0.25, 40)
    (lib,) = tmp_path.glob("rk4_*.so")
    return p, lib


def test_a_planted_library_is_never_loaded(monkeypatch, tmp_path, caplog):
    """A foreign .so under the expected name (no matching digest record) is rebuilt elsewhere."""
    monkeypatch.setenv("SAFE_RL_NATIVE_CACHE", str(tmp_path))
    native_mod.build.cache_clear()
    try:
        p, lib = _built_lib(tmp_path)
        # plant a library whose constructor would leave a mark if it ever ran
        mark = tmp_path / "pwned"
        src = tmp_path / "evil.c"
        src.write_text('#include <stdio.h>\n__attribute__((constructor)) static void f(void) {'
                       f' FILE *h = fopen("{mark}", "w"); if (h) fclose(h); }}\n'
                       'void safe_rl_rk4_interval(void) {}\n')
        import subprocess

        planted = tmp_path / "planted.so"
        subprocess.run(["cc", "-shared", "-fPIC", "-o", str(planted), str(src)], check=True)
        os.replace(planted, lib)  # a new file: the library this process has loaded stays as it was
        native_mod.build.cache_clear()
        with caplog.at_level(logging.WARNING):
            step = NativeRK4(p.native_system(), 0.25, 40)
        assert not mark.exists()  # its code never ran
        assert "does not match the digest" in caplog.text
        w = torch.full((2, 1), 0.225, dtype=torch.float64)
        assert step(p.start_state(2), p.prepare_param(w)).x.shape == (2, 2)
    finally:
        native_mod.build.cache_clear()


def test_a_cache_folder_others_can_write_is_not_used(monkeypatch, tmp_path, caplog):
    shared = tmp_path / "shared"
    shared.mkdir()
    shared.chmod(0o777)
    monkeypatch.setenv("SAFE_RL_NATIVE_CACHE", str(shared))
    native_mod.build.cache_clear()
    try:
        with caplog.at_level(logging.WARNING):
            NativeRK4(Pendulum().native_system(), 0.25, 40)
        assert "writable by others" in caplog.text and not list(shared.iterdir())
    finally:
        native_mod.build.cache_clear()


def test_a_library_changed_after_its_build_is_rebuilt(monkeypatch, tmp_path, caplog):
    monkeypatch.setenv("SAFE_RL_NATIVE_CACHE", str(tmp_path))
    native_mod.build.cache_clear()
    try:
        p, lib = _built_lib(tmp_path)
        assert stat.S_IMODE(tmp_path.stat().st_mode) == 0o700
        data = bytearray(lib.read_bytes())
        data[-1] ^= 0xFF
        # written as a new file and moved over it: changing the loaded library's own pages in
        # place would change the code this process runs (a crash at exit)
        changed = tmp_path / "changed.so"
        changed.write_bytes(bytes(data))
        os.replace(changed, lib)
        native_mod.build.cache_clear()
        with caplog.at_level(logging.WARNING):
            NativeRK4(p.native_system(), 0.25, 40)
        assert "does not match the digest" in caplog.text
    finally:
        native_mod.build.cache_clear()


@pytest.mark.parametrize("system,config,dtype,backend,warns", [
    ("pendulum", {"method": "rk4", "native": True}, torch.float64, "native-rk4", False),
    ("pendulum", {"method": "rk4", "native": True}, torch.float32, "eager-rk4", True),
    ("pendulum", {"method": "rk4"}, torch.float64, "eager-rk4", False),
    ("pendulum", {"method": "dopri5", "native": True}, torch.float64, "native-dopri5", False),
    ("pendulum", {"method": "dopri5", "native": True}, torch.float32, "eager-dopri5", True),
    ("pendulum", {}, torch.float64, "eager-dopri5", False),
    ("cart_pole", {"method": "rk4", "native": True}, torch.float64, "eager-rk4", True),
])
def test_the_backend_is_decided_once_and_stated(caplog, system, config, dtype, backend, warns):
    """One attribute says what integrates; one log line says it, a warning says why a native ask fell back."""
    from safe_rl.envs import CLFEnv
    from safe_rl.systems.registry import make_system

    with caplog.at_level(logging.INFO, logger="safe_rl.integration.integrator"):
        env = CLFEnv(make_system(system), 2, integrator=IntegratorConfig(**config), dtype=dtype)
    assert env.integrator.backend == backend
    lines = [r for r in caplog.records if r.name == "safe_rl.integration.integrator"]
    assert len(lines) == 1 and backend in lines[0].getMessage()
    assert (lines[0].levelno == logging.WARNING) == warns
