"""Decision intervals in plain C for systems that supply their closed loop in C (CPU only).

A compiled ``torch`` interval spends most of its time on per-call machinery (guards,
wrappers, buffer allocation), not on arithmetic; at the 20 lanes of one experiment that is
most of an interval's cost. A system that provides its vector field and goal event as two
small C functions (:class:`NativeSystem`) gets the whole interval — every RK4 substep
(:class:`NativeRK4`) or every adaptive Dormand–Prince step (:class:`NativeDopri5`), the entry
test and the entry refinement — as one C loop over lanes, built once with the system's C
compiler (well under a second) into a cache folder and called through ``ctypes`` (inside
``torch.compile``, as the custom operator ``safe_rl::native_interval``). The arithmetic is
that of :mod:`safe_rl.integration.rk4`, :mod:`safe_rl.integration.dopri5` and
:mod:`safe_rl.integration.events` (tested to agree to rounding).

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
tool), a record computed by anyone from public data (a plain SHA-256 beside the library, the old
scheme, proves nothing), a library of another source renamed to this one's name, and a library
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
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import torch

from safe_rl.integration.dopri5 import MAX_ATTEMPTS
from safe_rl.integration.events import IntervalResult

log = logging.getLogger(__name__)

KERNEL_SOURCE = Path(__file__).with_name("native") / "rk4_interval.c"
DOPRI5_SOURCE = Path(__file__).with_name("native") / "dopri5_interval.c"
CFLAGS = ("-O2", "-std=c99", "-fPIC", "-shared", "-fno-fast-math", "-ffp-contract=off")


class NativeUnavailable(RuntimeError):
    """No C compiler, or the build failed: the caller falls back to the ``torch`` path."""


@dataclass(frozen=True)
class NativeSystem:
    """A system's closed loop in C, for :class:`NativeRK4` and :class:`NativeDopri5`.

    ``source`` defines ``STATE_DIM``, ``PREP_DIM``, ``rhs(c, x, q, dx)`` and ``event(c, x)``
    (see ``native/rk4_interval.c``); ``constants`` are passed as ``c``. ``q`` is the lane's
    ``system.prepare_param(w)`` (``PREP_DIM`` columns).
    """

    source: str
    constants: tuple[float, ...]
    state_dim: int
    prep_dim: int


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
        dll = ctypes.CDLL(str(lib))
    except OSError as err:
        raise NativeUnavailable(f"could not load {lib}: {err}") from err
    fn = dll.safe_rl_rk4_interval
    fn.restype = None
    fn.argtypes = [ctypes.c_int64, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_double,
                   ctypes.c_int64, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
    fn = dll.safe_rl_dopri5_interval
    fn.restype = ctypes.c_int64
    fn.argtypes = [ctypes.c_int64, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_double,
                   ctypes.c_double, ctypes.c_double, ctypes.c_int64, ctypes.c_void_p, ctypes.c_void_p,
                   ctypes.c_void_p, ctypes.c_void_p]
    return dll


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


def kernel_source(system: NativeSystem) -> str:
    """What :func:`kernels` compiles: the system's C closed loop and both interval kernels."""
    return "\n".join((system.source, KERNEL_SOURCE.read_text(), DOPRI5_SOURCE.read_text()))


def kernels(system: NativeSystem) -> ctypes.CDLL:
    """The system's C closed loop built with both interval kernels (RK4 and Dormand-Prince)."""
    return build(kernel_source(system))


class NativeRK4:
    """One decision interval of ``system`` in C: ``(x, prepared) -> IntervalResult``.

    Args:
        system: the closed loop in C.
        duration: the interval, seconds.
        substeps: RK4 steps per interval.

    Raises:
        NativeUnavailable: if the kernel cannot be built here.

    Examples:
        >>> import torch
        >>> from safe_rl.systems import Pendulum
        >>> from safe_rl.integration.native import NativeRK4
        >>> p = Pendulum()
        >>> step = NativeRK4(p.native_system(), 0.25, 40)
        >>> w = torch.full((3, 1), 0.225, dtype=torch.float64)
        >>> step(p.start_state(3), p.prepare_param(w)).x.shape
        torch.Size([3, 2])
    """

    def __init__(self, system: NativeSystem, duration: float, substeps: int) -> None:
        if substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {substeps!r}")
        self.system = system
        self.duration = float(duration)
        self.substeps = int(substeps)
        self._fn = kernels(system).safe_rl_rk4_interval
        self._constants = torch.tensor(system.constants, dtype=torch.float64)
        self.handle = _register(self, (self.duration, self.substeps))

    def __call__(self, x: torch.Tensor, prepared: torch.Tensor) -> IntervalResult:
        """Integrate every lane of ``x`` (``(N, n)``, float64, CPU) with ``prepared`` held.

        Inside ``torch.compile`` the call is the custom operator ``safe_rl::native_interval``, so
        a compiled training step keeps the interval in its graph (one opaque node).
        """
        return _call(self, x, prepared)

    def run(self, x: torch.Tensor, prepared: torch.Tensor):
        """The C loop itself: ``(x_out, hit, hit_time)`` for float64 CPU inputs."""
        x, q, (x_out, hit, hit_time) = x.contiguous(), prepared.contiguous(), _outputs(x)
        self._fn(x.shape[0], x.data_ptr(), q.data_ptr(), self._constants.data_ptr(), self.duration, self.substeps,
                 x_out.data_ptr(), hit.data_ptr(), hit_time.data_ptr())
        return x_out, hit, hit_time


class NativeDopri5:
    """One decision interval of ``system`` by adaptive Dormand-Prince in C, lane by lane.

    The accelerator of :func:`safe_rl.integration.dopri5.integrate_dopri5` (first step
    ``duration / 4``, the same controller and goal-entry location; equal to it to rounding,
    tested): for the pendulum about a fifth of the stage evaluations of RK4 × 40 at a better
    end-time accuracy (``docs/speed.md``).

    Args:
        system: the closed loop in C.
        duration: the interval, seconds.
        rtol, atol: the error tolerances.
        max_attempts: step attempts per lane; a lane that spends them, or cannot proceed at all,
            ends NaN (the rules of :func:`~safe_rl.integration.dopri5.integrate_dopri5`).

    Raises:
        NativeUnavailable: if the kernel cannot be built here.

    Examples:
        >>> import torch
        >>> from safe_rl.systems import Pendulum
        >>> from safe_rl.integration.native import NativeDopri5
        >>> p = Pendulum()
        >>> step = NativeDopri5(p.native_system(), 0.25, rtol=1e-6, atol=1e-9)
        >>> w = torch.full((3, 1), 0.225, dtype=torch.float64)
        >>> step(p.start_state(3), p.prepare_param(w)).x.shape
        torch.Size([3, 2])
    """

    def __init__(self, system: NativeSystem, duration: float, *, rtol: float, atol: float,
                 max_attempts: int = MAX_ATTEMPTS) -> None:
        self.system = system
        self.duration, self.rtol, self.atol = float(duration), float(rtol), float(atol)
        self.max_attempts = int(max_attempts)
        self._fn = kernels(system).safe_rl_dopri5_interval
        self._constants = torch.tensor(system.constants, dtype=torch.float64)
        self._attempts = (ctypes.c_int64 * 2)()  # the slowest lane's attempts, and the sum over lanes
        self._lanes = 1
        self.handle = _register(self, (self.duration, self.rtol, self.atol, self.max_attempts))

    def __call__(self, x: torch.Tensor, prepared: torch.Tensor) -> IntervalResult:
        """Integrate every lane of ``x`` (``(N, n)``, float64, CPU) with ``prepared`` held."""
        return _call(self, x, prepared)

    def run(self, x: torch.Tensor, prepared: torch.Tensor):
        """The C loop itself: ``(x_out, hit, hit_time)``; a lane that cannot proceed ends NaN."""
        x, q, (x_out, hit, hit_time) = x.contiguous(), prepared.contiguous(), _outputs(x)
        n = x.shape[0]
        status = self._fn(n, x.data_ptr(), q.data_ptr(), self._constants.data_ptr(), self.duration, self.rtol,
                          self.atol, self.max_attempts, x_out.data_ptr(), hit.data_ptr(), hit_time.data_ptr(),
                          self._attempts)
        self._lanes = max(n, 1)
        if status != 0:
            raise RuntimeError(f"the native dopri5 kernel returned status {status}")
        return x_out, hit, hit_time

    @property
    def attempts(self) -> int:
        """The most step attempts any lane needed in the last interval (as the batched loop counts)."""
        return int(self._attempts[0])

    @property
    def mean_attempts(self) -> float:
        """Step attempts per lane in the last interval, averaged over the lanes."""
        return int(self._attempts[1]) / self._lanes


def _outputs(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Fresh contiguous ``(x_out, hit, hit_time)`` buffers for a kernel run on ``x`` ``(N, n)``."""
    n = x.shape[0]
    return x.new_empty(x.shape), torch.empty(n, dtype=torch.bool), torch.empty(n, dtype=torch.float64)


def _call(kernel, x: torch.Tensor, prepared: torch.Tensor) -> IntervalResult:
    s = kernel.system
    if x.device.type != "cpu" or prepared.device.type != "cpu":
        raise ValueError("the native interval kernels run on the CPU only")
    if x.ndim != 2 or x.shape[1] != s.state_dim or prepared.shape != (x.shape[0], s.prep_dim):
        raise ValueError(f"expected x (N, {s.state_dim}) and prepared (N, {s.prep_dim}), got "
                         f"{tuple(x.shape)} and {tuple(prepared.shape)}")
    x, q = x.to(torch.float64), prepared.to(torch.float64)
    if torch.compiler.is_compiling():
        x_out, hit, hit_time = native_interval(x, q, kernel.handle)
        return IntervalResult(x=x_out, hit=hit, hit_time=hit_time, attempts=0)
    x_out, hit, hit_time = kernel.run(x, q)
    attempts = kernel.attempts if isinstance(kernel, NativeDopri5) else kernel.substeps
    return IntervalResult(x=x_out, hit=hit, hit_time=hit_time, attempts=attempts)


#: one kernel per distinct (kind, system, settings), by handle, so that the custom operator (which
#: takes plain values) can find it; equal kernels share a handle, so a compiled graph that names
#: it serves every env of that system
_KERNELS: dict[int, NativeRK4 | NativeDopri5] = {}
_HANDLES: dict[tuple, int] = {}


def _register(kernel, settings: tuple) -> int:
    key = (type(kernel).__name__, kernel.system, settings)
    if key not in _HANDLES:
        _HANDLES[key] = len(_HANDLES)
        _KERNELS[_HANDLES[key]] = kernel
    return _HANDLES[key]


def _native_interval_cpu(x: torch.Tensor, prepared: torch.Tensor, handle: int
                         ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The ``run`` of the native kernel ``handle`` as a torch operator (for ``torch.compile``)."""
    if x.requires_grad or prepared.requires_grad:
        raise RuntimeError("safe_rl::native_interval has no gradient; call it on tensors that do not require grad")
    return _KERNELS[handle].run(x, prepared)


def _native_interval_shapes(x, prepared, handle):
    n = x.shape[0]
    return x.new_empty(x.shape), x.new_empty(n, dtype=torch.bool), x.new_empty(n)  # (run returns contiguous)


# Registered on the dispatcher directly (schema, CPU kernel, shape function) rather than through
# ``torch.library.custom_op``, whose Python wrappers (autograd, redispatch) cost several µs per call
# (``benchmarks/bench_native.py``: 2.7 µs of dispatch this way against about 10.7 µs); the operator
# is functional (no aliasing in its schema) and refuses inputs that require grad (training runs
# under ``no_grad``). A fragment of the ``safe_rl`` namespace, defined once per process.
try:
    native_interval = torch.ops.safe_rl.native_interval
except AttributeError:
    _LIBRARY = torch.library.Library("safe_rl", "FRAGMENT")
    _LIBRARY.define("native_interval(Tensor x, Tensor prepared, int handle) -> (Tensor, Tensor, Tensor)")
    _LIBRARY.impl("native_interval", _native_interval_cpu, "CPU")
    torch.library.register_fake("safe_rl::native_interval", _native_interval_shapes, lib=_LIBRARY)
    native_interval = torch.ops.safe_rl.native_interval
