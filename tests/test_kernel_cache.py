"""The native kernel cache trusts only what this package compiled: planted, linked or special files never load."""

from __future__ import annotations

import hashlib
import hmac
import logging
import os
import shutil
import stat
import subprocess
import tempfile
import threading
from pathlib import Path

import pytest

from safe_rl.integration import native_cache as native
from safe_rl.integration.native import kernel_source
from safe_rl.systems import Pendulum

pytestmark = pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler")

#: a library whose constructor leaves a witness file the moment anything loads it
PLANTED = """#include <stdio.h>
__attribute__((constructor)) static void planted(void) { FILE *h = fopen("%s", "w"); if (h) fclose(h); }
int planted_marker = 1;
void safe_rl_rk4_interval(void) {}
void safe_rl_dopri5_interval(void) {}
"""


@pytest.fixture
def cache(monkeypatch, tmp_path):
    """A fresh cache folder, a private temporary folder (to count what is left there), no built kernels."""
    folder, tmp = tmp_path / "cache", tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setenv("SAFE_RL_NATIVE_CACHE", str(folder))
    monkeypatch.setenv("TMPDIR", str(tmp))
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))
    native.build.cache_clear()
    yield folder
    native.build.cache_clear()


def _source() -> str:
    return kernel_source(Pendulum().native_system())


def _fresh_build():
    native.build.cache_clear()
    return native.build(_source())


def _plant(path: Path, witness: Path) -> bytes:
    """Compile the witness library into ``path``; its bytes."""
    src, out = path.with_name("planted.c"), path.with_name("planted.so")
    src.write_text(PLANTED % witness)
    subprocess.run(["cc", "-shared", "-fPIC", "-o", str(out), str(src)], check=True)
    src.unlink()
    os.replace(out, path)  # a new file: a library this process has loaded is never written over
    return path.read_bytes()


def _built_in_time(timeout: float = 60.0):
    """``build`` in a thread: a hang (a FIFO opened for reading) fails the test instead of blocking it."""
    out: dict = {}

    def target():
        try:
            out["dll"] = _fresh_build()
        except BaseException as err:  # reported below
            out["error"] = err

    t = threading.Thread(target=target, daemon=True)
    t.start()
    t.join(timeout)
    assert not t.is_alive(), "build() hung"
    if "error" in out:
        raise out["error"]
    return out["dll"]


def test_a_planted_library_with_its_sha256_beside_it_never_runs(cache, tmp_path, caplog):
    """Under the exact cache name, with its SHA-256 (the old record) and an HMAC under a key of its own."""
    cache.mkdir(mode=0o700)
    lib = cache / native.library_name(_source())
    witness = tmp_path / "constructor-ran"
    data = _plant(lib, witness)
    lib.with_suffix(".sha256").write_text(hashlib.sha256(data).hexdigest())
    forged = hmac.new(b"k" * native.KEY_BYTES, lib.name.encode() + b"\0" + data, hashlib.sha256).hexdigest()
    lib.with_suffix(native.RECORD_SUFFIX).write_text("hmac-sha256:" + forged)
    with caplog.at_level(logging.WARNING, logger="safe_rl.integration.native"):
        dll = _fresh_build()
    assert not witness.exists()  # its constructor never ran
    assert "is refused" in caplog.text
    assert not hasattr(dll, "planted_marker") and lib.read_bytes() != data  # rebuilt, replaced in place
    # and with the package's own key present, a record forged under another key is refused too
    _plant(lib, witness)
    lib.with_suffix(native.RECORD_SUFFIX).write_text("hmac-sha256:" + forged)
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="safe_rl.integration.native"):
        dll = _fresh_build()
    assert not witness.exists() and not hasattr(dll, "planted_marker")
    assert "does not match the digest" in caplog.text


def test_a_link_to_a_library_is_refused_even_to_a_verified_one(cache, tmp_path, caplog):
    _fresh_build()
    lib = cache / native.library_name(_source())
    real = lib.with_name("elsewhere.so")
    os.replace(lib, real)  # the very bytes its record was made from
    lib.symlink_to(real)
    with caplog.at_level(logging.WARNING, logger="safe_rl.integration.native"):
        _fresh_build()
    assert "the library: it is a symbolic link" in caplog.text
    assert stat.S_ISREG(os.lstat(lib).st_mode)  # the link itself was replaced, its target left alone
    # a link to a planted library: never followed, never loaded
    witness = tmp_path / "constructor-ran"
    lib.unlink()
    _plant(real, witness)
    lib.symlink_to(real)
    dll = _fresh_build()
    assert not witness.exists() and not hasattr(dll, "planted_marker")


def _make(kind: str, path: Path) -> None:
    """Replace ``path`` with a ``kind`` of thing that must not be read as a cache file."""
    if path.exists() or path.is_symlink():
        path.unlink()
    if kind == "fifo":
        os.mkfifo(path, 0o600)
    elif kind == "symlink":
        target = path.with_name("target-" + path.name)
        target.write_bytes(b"x" * native.KEY_BYTES)
        target.chmod(0o600)
        path.symlink_to(target)
    elif kind == "folder":
        path.mkdir()
    elif kind == "shared":  # a regular file others may write (or, for the key, read)
        path.write_bytes(b"x" * native.KEY_BYTES)
        path.chmod(0o644 if path.name == native.KEY_FILE else 0o622)
    else:
        raise AssertionError(kind)


@pytest.mark.parametrize("entry", ["library", "record", "key"])
@pytest.mark.parametrize("kind", ["fifo", "symlink", "folder", "shared"])
def test_special_files_are_refused_without_hanging_and_replaced(cache, caplog, entry, kind):
    _fresh_build()
    lib = cache / native.library_name(_source())
    path = {"library": lib, "record": lib.with_suffix(native.RECORD_SUFFIX), "key": cache / native.KEY_FILE}[entry]
    _make(kind, path)
    with caplog.at_level(logging.WARNING, logger="safe_rl.integration.native"):
        dll = _built_in_time()
    assert hasattr(dll, "safe_rl_rk4_interval") and "is refused" in caplog.text
    if kind == "folder":  # it cannot be replaced atomically: this process uses its own build, uncached
        assert "could not be cached" in caplog.text and path.is_dir()
    else:  # replaced by a regular private file, and what is cached now verifies
        st = os.lstat(path)
        assert stat.S_ISREG(st.st_mode) and stat.S_IMODE(st.st_mode) & 0o077 == 0
        assert native._verified(lib) is None
        if entry == "key":
            assert "native kernel key" in caplog.text and st.st_size == native.KEY_BYTES
    assert not list(Path(tempfile.gettempdir()).iterdir())  # no build folder left anywhere
    assert not [p for p in cache.iterdir() if p.name.startswith(".")]


def test_no_build_leaves_a_folder_behind(cache, tmp_path, monkeypatch):
    tmp = Path(tempfile.gettempdir())
    _fresh_build()
    assert sorted(p.name for p in cache.iterdir()) == sorted(
        [native.KEY_FILE, native.library_name(_source()), Path(native.library_name(_source())).stem + ".hmac"])
    lib = cache / native.library_name(_source())
    for _ in range(3):  # a refused library, rebuilt each time
        lib.write_bytes(b"not a library")
        _fresh_build()
    shared = tmp_path / "shared"  # a cache folder others can write: each build in a temporary folder
    shared.mkdir(mode=0o777)
    shared.chmod(0o777)
    monkeypatch.setenv("SAFE_RL_NATIVE_CACHE", str(shared))
    for _ in range(2):
        _fresh_build()
    assert not list(shared.iterdir()) and not list(tmp.iterdir())
    assert len(list(cache.iterdir())) == 3


def test_a_second_build_reuses_the_cache(cache, monkeypatch):
    compiled = []
    real = native._compile
    monkeypatch.setattr(native, "_compile", lambda *a: compiled.append(a) or real(*a))
    _fresh_build()
    lib = cache / native.library_name(_source())
    stamp = lib.stat().st_mtime_ns
    _fresh_build()
    _fresh_build()
    assert len(compiled) == 1 and lib.stat().st_mtime_ns == stamp
    key = cache / native.KEY_FILE
    assert stat.S_IMODE(key.stat().st_mode) == 0o600 and key.stat().st_size == native.KEY_BYTES
    # a library copied under another source's name (with its valid record) is not that source's
    other = native.library_name(_source() + "\n/* another system */\n")
    shutil.copy(lib, cache / other)
    shutil.copy(lib.with_suffix(native.RECORD_SUFFIX), (cache / other).with_suffix(native.RECORD_SUFFIX))
    assert "does not match" in native._verified(cache / other)
