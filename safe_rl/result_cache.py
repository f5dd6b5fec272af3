"""A private on-disk cache of expensive numerical results, stored as JSON (data, never code).

The folder is ``$SAFE_RL_CACHE/<kind>``, else ``$XDG_CACHE_HOME/safe_rl/<kind>``, else
``~/.cache/safe_rl/<kind>``, created with owner-only permissions. An entry is named by the
SHA-256 of its key (every input the result depends on, the package source that computes it
included), written atomically, and read back only if it parses as JSON and carries that same
key; anything else is ignored with a warning and recomputed.

Examples:
    >>> import tempfile, os
    >>> from safe_rl.result_cache import ResultCache
    >>> cache = ResultCache("doc", root=tempfile.mkdtemp())
    >>> cache.get_or_compute({"x": 2}, lambda: {"square": 4})
    {'square': 4}
    >>> cache.get({"x": 2})
    {'square': 4}
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import tempfile
from pathlib import Path
from typing import Any, Callable

log = logging.getLogger(__name__)


def cache_root() -> Path:
    """The folder every kind of cached result lives under (see the module docstring)."""
    if os.environ.get("SAFE_RL_CACHE"):
        return Path(os.environ["SAFE_RL_CACHE"])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "safe_rl"


def source_digest(*paths: str | os.PathLike) -> str:
    """SHA-256 over the given source files (a result computed by older code is not reused)."""
    h = hashlib.sha256()
    for p in paths:
        h.update(Path(p).read_bytes())
    return h.hexdigest()


class ResultCache:
    """JSON results by key under ``cache_root()/kind`` (or ``root/kind``)."""

    def __init__(self, kind: str, root: str | os.PathLike | None = None) -> None:
        self.folder = Path(root if root is not None else cache_root()) / kind

    @staticmethod
    def _name(key: dict) -> tuple[str, str]:
        blob = json.dumps(key, sort_keys=True, default=str)
        return hashlib.sha256(blob.encode()).hexdigest()[:32], blob

    def path(self, key: dict) -> Path:
        """Where the entry for ``key`` lives."""
        return self.folder / f"{self._name(key)[0]}.json"

    def get(self, key: dict) -> Any | None:
        """The cached value for ``key``, or ``None``."""
        path = self.path(key)
        if not path.is_file():
            return None
        try:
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
            fd, tmp = tempfile.mkstemp(dir=self.folder, prefix=".tmp-", suffix=".json")
            with os.fdopen(fd, "w") as fh:
                json.dump({"key": blob, "value": value}, fh)
            os.replace(tmp, self.folder / f"{name}.json")
        except OSError as err:
            log.warning("could not write the cache entry under %s (%s)", self.folder, err)

    def get_or_compute(self, key: dict, compute: Callable[[], Any], use: bool = True) -> Any:
        """The cached value, or ``compute()`` stored for next time (``use=False``: always compute)."""
        if use:
            value = self.get(key)
            if value is not None:
                return value
        value = compute()
        self.put(key, value)
        return value
