"""A private on-disk cache of expensive numerical results, stored as JSON (data, never code).

The folder is ``$SAFE_RL_CACHE/<kind>``, else ``$XDG_CACHE_HOME/safe_rl/<kind>``, else
``~/.cache/safe_rl/<kind>``, created with owner-only permissions. An entry is named by the
SHA-256 of its key, written atomically, and read back only if it is a regular file that parses
as JSON and carries that same key; anything else is ignored with a warning and recomputed.

**A key that cannot be stale.** :func:`computation_key` builds the key of a result computed for
a system from everything the computation executed:

* the row and its settings (an integrator config among them, field by field);
* the system's class (module and qualified name) and a canonical description of its instance
  state (every attribute its constructor set, not only ``.params``: a system with no ``.params``
  is keyed the same way, so two constructor arguments never share a key);
* the source of the modules that compute it and of the system's classes, with every module of
  their own packages those import (at any depth, imports inside functions included), the C
  sources (``*.c``, ``*.h``) of those packages and the system's native C source;
* the versions of safe_rl, Python, torch, numpy, scipy and torchrl.

A system whose state holds something with no canonical description (a function, an open
file, an arbitrary object: its ``repr`` may omit its state or show only its address) gets no key
(``None``): its results are computed every time, never cached, because no key could tell two
such systems apart. A digest detects a change, not a deliberate editor of the cache folder.

Examples:
    >>> import tempfile, os
    >>> from safe_rl.price_of_safety.result_cache import ResultCache, computation_key
    >>> cache = ResultCache("doc", root=tempfile.mkdtemp())
    >>> cache.get_or_compute({"x": 2}, lambda: {"square": 4})
    {'square': 4}
    >>> cache.get({"x": 2})
    {'square': 4}
    >>> from safe_rl.systems import Pendulum
    >>> key = computation_key("doc", Pendulum(), modules=["safe_rl.price_of_safety.bounds"], grid=16)
    >>> key == computation_key("doc", Pendulum(), modules=["safe_rl.price_of_safety.bounds"], grid=16)
    True
    >>> key == computation_key("doc", Pendulum(u_max=0.3), modules=["safe_rl.price_of_safety.bounds"], grid=16)
    False
"""

from __future__ import annotations

import ast
import dataclasses
import enum
import hashlib
import importlib.util
import json
import logging
import os
import platform
import stat
import sys
from pathlib import Path
from typing import Any, Callable, Iterable

from safe_rl.files import write_atomically

log = logging.getLogger(__name__)

#: an entry larger than this is not read (the price-of-safety rows are a few kilobytes)
MAX_ENTRY_BYTES = 16 << 20
#: the distributions whose code the cached numbers also ran through
DEPENDENCIES = ("torch", "numpy", "scipy", "torchrl")


def cache_root() -> Path:
    """The folder every kind of cached result lives under (see the module docstring)."""
    if os.environ.get("SAFE_RL_CACHE"):
        return Path(os.environ["SAFE_RL_CACHE"])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "safe_rl"


def _read_source(path: Path) -> bytes:
    """The bytes of one source file (the one place keys read source: tests replace it)."""
    return path.read_bytes()


def source_digest(*paths: str | os.PathLike) -> str:
    """SHA-256 over the given files, each with its name and length (so no two lists collide)."""
    h = hashlib.sha256()
    for p in paths:
        data = _read_source(Path(p))
        h.update(f"{Path(p).name}\0{len(data)}\0".encode())
        h.update(data)
    return h.hexdigest()


class Undescribable(ValueError):
    """A value with no canonical description, so no cache key can stand for it."""


def describe(value: Any, where: str = "value") -> Any:
    """A canonical JSON description of ``value``'s content: equal exactly when the contents are.

    Described: ``None``, booleans, numbers, strings, bytes, enums, lists, tuples, sets, dicts,
    dataclass instances (field by field), classes (by qualified name), torch tensors and numpy
    arrays (dtype, shape and a digest of the bytes), and :class:`ControlAffineSystem` instances
    (:func:`describe_system`). Anything else raises :class:`Undescribable` naming ``where``.

    Examples:
        >>> describe({"b": (1, 2.5), "a": None})
        {'dict': [['a', None], ['b', [1, 2.5]]]}
        >>> describe(object(), "system.helper")
        Traceback (most recent call last):
        ...
        safe_rl.price_of_safety.result_cache.Undescribable: system.helper: a value of type object has no canonical description
    """
    from safe_rl.systems.base import ControlAffineSystem

    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, enum.Enum):
        return {"enum": _qualified(type(value)), "name": value.name}
    if type(value) in (int, float):
        return value
    if isinstance(value, bytes):
        return {"bytes": hashlib.sha256(value).hexdigest()}
    if isinstance(value, (list, tuple)):
        return [describe(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, (set, frozenset)):
        return {"set": sorted((describe(v, f"{where}{{}}") for v in value), key=_blob)}
    if isinstance(value, dict):
        pairs = [[describe(k, f"{where} key"), describe(v, f"{where}[{k!r}]")] for k, v in value.items()]
        return {"dict": sorted(pairs, key=lambda kv: _blob(kv[0]))}
    if isinstance(value, type):
        return {"class": _qualified(value)}
    if dataclasses.is_dataclass(value):
        return {"dataclass": _qualified(type(value)),
                "fields": {f.name: describe(getattr(value, f.name), f"{where}.{f.name}")
                           for f in dataclasses.fields(value)}}
    if isinstance(value, ControlAffineSystem):
        return describe_system(value, where)
    torch, np = sys.modules.get("torch"), sys.modules.get("numpy")
    if torch is not None and isinstance(value, torch.Tensor):
        t = value.detach().to("cpu").contiguous()
        return {"tensor": str(t.dtype), "shape": list(t.shape), "device": value.device.type,
                "sha256": hashlib.sha256(t.reshape(-1).view(torch.uint8).numpy().tobytes()).hexdigest()}
    if np is not None and isinstance(value, np.generic):
        return {"numpy": value.dtype.str, "value": describe(value.item(), where)}
    if np is not None and isinstance(value, np.ndarray):
        if value.dtype.hasobject:
            raise Undescribable(f"{where}: a numpy array of Python objects has no canonical description")
        a = np.ascontiguousarray(value)
        return {"ndarray": a.dtype.str, "shape": list(a.shape), "sha256": hashlib.sha256(a.tobytes()).hexdigest()}
    if isinstance(value, (int, float)):  # a subclass: its class too (it may compute differently)
        return {"number": _qualified(type(value)), "value": float(value) if isinstance(value, float) else int(value)}
    raise Undescribable(f"{where}: a value of type {type(value).__name__} has no canonical description")


def describe_system(system: Any, where: str = "system") -> dict:
    """The system's class and a canonical description of every instance attribute (``vars``)."""
    if not hasattr(system, "__dict__"):
        raise Undescribable(f"{where}: a {type(system).__name__} without instance attributes cannot be described")
    return {"class": _qualified(type(system)),
            "state": {k: describe(v, f"{where}.{k}") for k, v in sorted(vars(system).items())}}


def _qualified(cls: type) -> str:
    return f"{cls.__module__}.{cls.__qualname__}"


def _blob(value: Any) -> str:
    return json.dumps(value, sort_keys=True, allow_nan=True)


#: the import names of a source, by (module, digest of its bytes): each version is parsed once
_IMPORTS: dict[tuple[str, str], frozenset[str]] = {}


def _imported(name: str, is_package: bool, data: bytes) -> frozenset[str]:
    """Every module name ``data`` (module ``name``'s source) may import, with their parent packages."""
    memo = (name, hashlib.sha256(data).hexdigest())
    if memo not in _IMPORTS:
        found: set[str] = set()
        for node in ast.walk(ast.parse(data)):
            if isinstance(node, ast.Import):
                found.update(alias.name for alias in node.names)
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    parts = (name if is_package else name.rpartition(".")[0]).split(".")
                    package = ".".join(parts[:len(parts) - node.level + 1])
                    base = f"{package}.{base}" if base else package
                found.add(base)
                found.update(f"{base}.{alias.name}" for alias in node.names)  # submodules named in a from
        _IMPORTS[memo] = frozenset(
            ".".join(parts[:i]) for parts in (n.split(".") for n in found) for i in range(1, len(parts) + 1))
    return _IMPORTS[memo]


def _top_level(name: str) -> tuple[Path, bool] | None:
    """``(source file, is a package)`` of the top-level module ``name`` (found, not imported)."""
    module = sys.modules.get(name)
    origin = getattr(module, "__file__", None)
    if origin is None and module is None:
        try:
            spec = importlib.util.find_spec(name)
        except (ImportError, ValueError):
            spec = None
        origin = getattr(spec, "origin", None)
    if not origin or not str(origin).endswith(".py"):
        return None
    return Path(origin), Path(origin).name == "__init__.py"


def _module_file(name: str) -> tuple[Path, bool] | None:
    """``(source file, is a package)`` of the module ``name`` without importing anything.

    ``None`` for a name that is no module with Python source (``f`` of ``from m import f``).
    """
    root, _, rest = name.partition(".")
    top = _top_level(root)
    if top is None or not rest:
        return top
    if not top[1]:
        return None
    base = top[0].parent.joinpath(*rest.split("."))
    if (base / "__init__.py").is_file():
        return base / "__init__.py", True
    return (base.with_suffix(".py"), False) if base.with_suffix(".py").is_file() else None


def module_sources(*modules: str) -> list[Path]:
    """The files whose code ``modules`` run: their sources, their packages' imports, their C sources.

    For each module: its own source and, transitively, that of every module of the same
    top-level package it imports anywhere (function-level imports too, and the packages a
    dotted import executes), plus every ``*.c`` and ``*.h`` file under that package's folder.
    Found by reading the sources, without importing anything (so a module imported by a name
    in a string, ``importlib.import_module(name)``, is not followed: the modules a computation
    runs through must import what they use). Sorted by module name, then path.

    Raises:
        Undescribable: a module has no Python source file (e.g. a class defined interactively).

    Examples:
        >>> names = [p.name for p in module_sources("safe_rl.price_of_safety")]
        >>> {"extremals.py", "safe_family.py", "integrator.py", "rk4_interval.c"} <= set(names)
        True
    """
    files: dict[str, Path] = {}
    for m in modules:
        if _module_file(m) is None:
            raise Undescribable(f"module {m!r} has no Python source file to digest")
    todo = list(modules)
    while todo:
        name = todo.pop()
        found = None if name in files else _module_file(name)
        if found is None:
            continue
        path, is_package = found
        files[name] = path
        root = name.partition(".")[0]
        todo.extend(dep for dep in _imported(name, is_package, _read_source(path))
                    if dep.partition(".")[0] == root and dep not in files)
    c_sources: set[Path] = set()
    for root in {n.partition(".")[0] for n in files}:
        top = _top_level(root)
        if top is not None and top[1]:
            c_sources.update(p for pattern in ("*.c", "*.h") for p in top[0].parent.rglob(pattern))
    return [files[n] for n in sorted(files)] + sorted(c_sources)


def versions() -> dict[str, str | None]:
    """The versions of safe_rl, Python and :data:`DEPENDENCIES` (``None``: not installed)."""
    from importlib import metadata

    import safe_rl

    out: dict[str, str | None] = {"safe_rl": safe_rl.__version__, "python": platform.python_version()}
    for dist in DEPENDENCIES:
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = None
    return out


def computation_key(row: str, system: Any, *, modules: Iterable[str], **settings: Any) -> dict | None:
    """The key of ``row`` computed for ``system`` by ``modules`` with ``settings`` (see the module docstring).

    Args:
        row: what is computed.
        system: the system it is computed for.
        modules: the modules that compute it (``__name__`` of the caller, typically); what they
            import within their packages is followed.
        settings: everything else the computation is given (an ``IntegratorConfig`` among them).

    Returns:
        The key, or ``None`` when the system (or a setting) has no canonical description: the
        result must then be computed every time (:meth:`ResultCache.get_or_compute` does that
        for ``None``), and a warning says why.
    """
    try:
        described = {"system": describe_system(system), "settings": describe(settings, "settings")}
        classes = [c for c in type(system).__mro__ if c.__module__ not in ("builtins", "abc")]
        files = module_sources(*modules, *(c.__module__ for c in classes))
    except Undescribable as err:
        log.warning("%s of %s is not cached: %s", row, type(system).__name__, err)
        return None
    native = system.native_system() if hasattr(system, "native_system") else None
    return {"row": row, **described, "source": source_digest(*files),
            "native": None if native is None else {"source": hashlib.sha256(native.source.encode()).hexdigest(),
                                                   "constants": describe(native.constants, "native constants")},
            "versions": versions()}


class ResultCache:
    """JSON results by key under ``cache_root()/kind`` (or ``root/kind``)."""

    def __init__(self, kind: str, root: str | os.PathLike | None = None) -> None:
        self.folder = Path(root if root is not None else cache_root()) / kind

    @staticmethod
    def _name(key: dict) -> tuple[str, str]:
        try:  # JSON data only: a ``str()`` of an object could hide what differs between two keys
            blob = json.dumps(key, sort_keys=True)
        except TypeError as err:
            raise ValueError(f"a cache key must be JSON data ({err})") from None
        return hashlib.sha256(blob.encode()).hexdigest()[:32], blob

    def path(self, key: dict) -> Path:
        """Where the entry for ``key`` lives."""
        return self.folder / f"{self._name(key)[0]}.json"

    def get(self, key: dict) -> Any | None:
        """The cached value for ``key``, or ``None``."""
        path = self.path(key)
        try:
            st = os.lstat(path)
        except OSError:
            return None
        try:
            if not stat.S_ISREG(st.st_mode) or st.st_size > MAX_ENTRY_BYTES:
                raise ValueError("not a regular file of at most "
                                 f"{MAX_ENTRY_BYTES} bytes")  # a link, a FIFO, a device: never opened
            data = json.loads(path.read_text())
            if data.get("key") != self._name(key)[1]:
                raise ValueError("the entry belongs to another key")
            return data["value"]
        except (OSError, ValueError, KeyError, AttributeError) as err:
            log.warning("ignoring the unreadable cache entry %s (%s)", path, err)
            return None

    def put(self, key: dict, value: Any) -> None:
        """Store ``value`` (JSON-serialisable) atomically; a cache that cannot be written is skipped."""
        name, blob = self._name(key)
        try:
            self.folder.mkdir(parents=True, exist_ok=True, mode=0o700)
            text = json.dumps({"key": blob, "value": value})
            write_atomically(self.folder / f"{name}.json", lambda fh: fh.write(text.encode()), mode=0o600)
        except OSError as err:
            log.warning("could not write the cache entry under %s (%s)", self.folder, err)

    def get_or_compute(self, key: dict | None, compute: Callable[[], Any], use: bool = True) -> Any:
        """The cached value, or ``compute()`` stored for next time.

        ``use=False``: always compute (and overwrite). ``key=None`` (a computation with no key,
        see :func:`computation_key`): always compute, store nothing.
        """
        if key is None:
            return compute()
        if use:
            value = self.get(key)
            if value is not None:
                return value
        value = compute()
        self.put(key, value)
        return value
