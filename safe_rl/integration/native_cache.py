"""Building the native kernels and keeping them in a cache that trusts only its own builds.

The cache folder is ``$SAFE_RL_NATIVE_CACHE``, else ``$XDG_CACHE_HOME/safe_rl/native``, else
``~/.cache/safe_rl/native``, created with owner-only permissions. It is used only if it is a
folder of the user's own that nobody else can write; otherwise (with a warning) each library is
built in a temporary folder that is removed once the library is loaded. A library is named by a
digest of its source, the compiler's path and the flags.

**What a cached library must be to load.** Its bytes (and its name) must carry the HMAC-SHA256
that this package recorded when it compiled them, keyed with a secret of 32 random bytes the
package keeps in the cache folder (``hmac.key``: written at the first build to a fresh
owner-only file made with ``O_EXCL`` and hard-linked into place, so it appears whole or not at
all; refused and replaced if it is a link, not a regular file, not 32 bytes, or readable or
writable by others). The library, its record (``.hmac``) and the key must be regular files of the
user's own that nobody else can write; each is examined with ``lstat`` and opened with
``O_NOFOLLOW | O_NONBLOCK`` (a link, a FIFO, a device or a folder is refused without being read,
so none can hang or redirect a build). A refused library is rebuilt and atomically replaced, with
a warning naming why; it is never loaded. A library this process has just compiled is loaded from
its private build folder before it is moved into the cache, so what runs is what was compiled.

Trust model: a file written *as this user* could as well replace this package or the user's shell
profile, so no check here stops such a writer (it could read the key). What the key stops is
anything that can put files into the cache without reading the key: a library and its digest
record copied in from elsewhere (another user's or machine's cache, a backup, an archive, a sync
tool), a record computed by anyone from public data (a plain SHA-256 beside the library
proves nothing), a library of another source renamed to this one's name, and a library
truncated or changed after its build. A plain digest would stop only the last. (A whole cache
folder copied in *with* its key is trusted, as the user's own.) A key, rather than trusting only
the libraries this process compiled, keeps one build per source for every process (each Ray
worker, each test worker) instead of one per process.
"""

from __future__ import annotations

import ctypes
import hashlib
import hmac
import logging
import os
import secrets
import shutil
import stat
import subprocess
import tempfile
from functools import lru_cache
from pathlib import Path

log = logging.getLogger(__name__)

CFLAGS = ("-O2", "-std=c99", "-fPIC", "-shared", "-fno-fast-math", "-ffp-contract=off")


class NativeUnavailable(RuntimeError):
    """No C compiler, or the build failed: the caller falls back to the ``torch`` path."""


def cache_dir() -> Path:
    """Where built libraries are kept (see the module docstring)."""
    if os.environ.get("SAFE_RL_NATIVE_CACHE"):
        return Path(os.environ["SAFE_RL_NATIVE_CACHE"])
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "safe_rl" / "native"


def _compiler() -> str:
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return name
    raise NativeUnavailable("no C compiler found (set CC, or install gcc)")


#: the secret the cached libraries' records are keyed with, in the cache folder
KEY_FILE = "hmac.key"
KEY_BYTES = 32
#: beside ``rk4_<digest>.so``: ``rk4_<digest>.hmac``
RECORD_SUFFIX = ".hmac"
_RECORD_PREFIX = b"hmac-sha256:"
_RECORD_LIMIT = 256
#: a cached library larger than this is refused unread (the kernels are tens of kilobytes)
MAX_LIBRARY_BYTES = 64 << 20
_OPEN_FLAGS = os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)


class _Refused(Exception):
    """A cache entry that is not read: why, for the warning."""


def _private(st: os.stat_result) -> bool:
    """Owned by this user and writable by nobody else (what the cache folder and its files must be)."""
    if not hasattr(os, "geteuid"):  # no ownership to check (Windows): accept
        return True
    return st.st_uid == os.geteuid() and not st.st_mode & (stat.S_IWGRP | stat.S_IWOTH)


def _read_regular(path: Path, limit: int, *, secret: bool = False) -> bytes:
    """The bytes of ``path`` if it is a private regular file of at most ``limit`` bytes.

    Examined with ``lstat`` before anything opens it, then opened with ``O_NOFOLLOW |
    O_NONBLOCK`` and checked again on the descriptor, so a link, a FIFO, a device or a folder is
    refused without being followed or read. ``secret``: others may not read it either.

    Raises:
        FileNotFoundError: there is nothing at ``path``.
        _Refused: with the reason, for anything else that is not such a file.
    """
    st = os.lstat(path)
    if stat.S_ISLNK(st.st_mode):
        raise _Refused("it is a symbolic link")
    if not stat.S_ISREG(st.st_mode):
        raise _Refused("it is not a regular file")
    try:
        fd = os.open(path, _OPEN_FLAGS)
    except FileNotFoundError:
        raise
    except OSError as err:
        raise _Refused(f"it cannot be opened ({err.strerror})") from None
    with os.fdopen(fd, "rb") as fh:
        now = os.fstat(fd)
        if not stat.S_ISREG(now.st_mode) or (now.st_dev, now.st_ino) != (st.st_dev, st.st_ino):
            raise _Refused("it was replaced while it was being opened")
        if not _private(now):
            raise _Refused("it is not owned by this user or is writable by others")
        if secret and hasattr(os, "geteuid") and now.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
            raise _Refused("others can read it")
        if now.st_size > limit:
            raise _Refused(f"it is larger than {limit} bytes")
        data = fh.read(limit + 1)
    if len(data) > limit:
        raise _Refused(f"it is larger than {limit} bytes")
    return data


def _key(folder: Path, *, create: bool) -> bytes | None:
    """The secret the records in ``folder`` are keyed with (see the module docstring).

    ``create=False``: ``None`` when there is no usable key (then no record is trusted).
    ``create=True``: an absent key is created atomically (the first of several processes wins);
    a refused one is replaced atomically, with a warning (every record it signed is void).

    Raises:
        OSError: a key cannot be written (e.g. a folder is in its way).
    """
    path = folder / KEY_FILE
    try:
        key = _read_regular(path, KEY_BYTES, secret=True)
        if len(key) == KEY_BYTES:
            return key
        why = f"it does not hold {KEY_BYTES} bytes"
    except FileNotFoundError:
        why = None
    except _Refused as err:
        why = str(err)
    if not create:
        return None
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".key-")  # O_EXCL, owner-only
    try:
        key = secrets.token_bytes(KEY_BYTES)
        with os.fdopen(fd, "wb") as fh:
            fh.write(key)
        if why is None:
            try:
                os.link(tmp, path)  # atomic, and fails where another process created the key first
                return key
            except FileExistsError:
                theirs = _key(folder, create=False)
                if theirs is not None:
                    return theirs
                why = "another process left an unusable key"
        log.warning("native kernel key %s is refused (%s); replacing it (every cached kernel is rebuilt)", path, why)
        os.replace(tmp, path)
        return key
    finally:
        if os.path.lexists(tmp):
            os.unlink(tmp)


def _mac(key: bytes, name: str, data: bytes) -> bytes:
    """The record of the library ``name`` with bytes ``data``: an HMAC-SHA256 of both."""
    return _RECORD_PREFIX + hmac.new(key, name.encode() + b"\0" + data, hashlib.sha256).hexdigest().encode()


def _cache_folder() -> Path | None:
    """The cache folder, created private; ``None`` (with a warning) if it is not the user's own."""
    folder = cache_dir()
    try:
        folder.mkdir(parents=True, exist_ok=True, mode=0o700)
        st = folder.stat()
        if stat.S_ISDIR(st.st_mode) and _private(st):
            return folder
        why = "it is not owned by this user or is writable by others"
    except OSError as err:  # e.g. a read-only home, or a file in the way
        why = f"it cannot be created ({err.strerror})"
    log.warning("native kernel cache %s is not used: %s; building in a temporary folder instead", folder, why)
    return None


def _verified(lib: Path) -> str | None:
    """``None`` if the cached ``lib`` may be loaded, else why not (see the module docstring).

    Raises:
        FileNotFoundError: there is no ``lib``.
    """
    try:
        data = _read_regular(lib, MAX_LIBRARY_BYTES)
    except _Refused as err:
        return f"the library: {err}"
    key = _key(lib.parent, create=False)
    if key is None:
        return "there is no usable key to check its record with"
    try:
        record = _read_regular(lib.with_suffix(RECORD_SUFFIX), _RECORD_LIMIT).strip()
    except FileNotFoundError:
        return "it has no record of the digest this package computed when it built it"
    except _Refused as err:
        return f"its digest record: {err}"
    if not hmac.compare_digest(record, _mac(key, lib.name, data)):
        return "it does not match the digest this package recorded when it built it"
    return None


def _compile(cc: str, source: str, folder: Path, name: str) -> Path:
    """Build ``source`` into ``folder / name`` (``folder``: a private build folder) and return that path."""
    src = folder / "kernel.c"
    src.write_text(source)
    out = folder / name
    proc = subprocess.run([cc, *CFLAGS, "-o", str(out), str(src), "-lm"], capture_output=True, text=True,
                          check=False)
    if proc.returncode != 0:
        raise NativeUnavailable(f"{cc} failed to build the native interval kernels:\n{proc.stderr.strip()}")
    os.chmod(out, 0o700)
    return out


def _install(built: Path, lib: Path) -> None:
    """Record ``built``'s digest under the folder's key and move both into place (each atomically).

    A process that reads between the two moves sees the new library with the old record: it loads
    it only if the old record vouches for these very bytes, and otherwise rebuilds.
    """
    key = _key(lib.parent, create=True)
    record = built.with_suffix(RECORD_SUFFIX)
    record.write_bytes(_mac(key, lib.name, built.read_bytes()))
    os.chmod(record, 0o600)
    os.replace(built, lib)  # replaces a link or a FIFO itself, never what it points to
    os.replace(record, lib.with_suffix(RECORD_SUFFIX))


def _load(lib: Path) -> ctypes.CDLL:
    try:
        return ctypes.CDLL(str(lib))
    except OSError as err:
        raise NativeUnavailable(f"could not load {lib}: {err}") from err


def library_name(source: str) -> str:
    """The cache file name of ``source``'s library: a digest of the source, the compiler's path and the flags."""
    cc = _compiler()
    resolved = shutil.which(cc) or cc
    digest = hashlib.sha256("\0".join((resolved, *CFLAGS, source)).encode()).hexdigest()[:24]
    return f"rk4_{digest}.so"


@lru_cache(maxsize=None)
def build(source: str) -> ctypes.CDLL:
    """Compile ``source`` and load it: from the cache if a verified build is there, else built and cached.

    See the module docstring for what a cached library must be to load; a refused one is rebuilt
    and replaced, with a warning. Nothing is left behind but the library, its record and the key.
    """
    cc = _compiler()
    name = library_name(source)
    folder = _cache_folder()
    if folder is not None:
        lib = folder / name
        try:
            why = _verified(lib)
        except FileNotFoundError:
            pass
        else:
            if why is None:
                return _load(lib)
            log.warning("native kernel %s is refused (%s); rebuilding and replacing it", lib, why)
    with tempfile.TemporaryDirectory(prefix=".build-" if folder else "safe_rl_native_", dir=folder) as tmp:
        built = _compile(shutil.which(cc) or cc, source, Path(tmp), name)
        dll = _load(built)  # what this process compiled, before anyone else can reach it (the mapping
        # outlives the file: moving it into the cache, or removing the build folder, leaves it loaded)
        if folder is not None:
            try:
                _install(built, folder / name)
            except OSError as err:  # e.g. a folder in the way of the library, its record or the key
                log.warning("native kernel %s could not be cached (%s); this process uses its own build",
                            folder / name, err)
    return dll
