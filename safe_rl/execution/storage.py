"""Where a suite's or sweep's files live: a folder, or a URI every node of a cluster reaches.

``--out`` may be a plain folder (on one machine, or on a filesystem every node mounts at the same
path) or a URI: one :mod:`pyarrow.fs` opens (``file://``, ``s3://``, ``gs://``, ``hdfs://``), else
one of an installed :mod:`fsspec` filesystem, wrapped for pyarrow as Ray wraps it for its
``storage_path``.

Every file is read and written on a local folder, :attr:`Storage.local`, with the same checks as
always (:mod:`safe_rl.files`); a URI adds copies at the edges, never a second way of writing:

- the driver :meth:`~Storage.pull`\\ s the URI's files (checkpoints aside) into a staging folder
  before it looks at them, and :meth:`~Storage.push`\\ es each file it writes (records,
  results, tables) as soon as it is written;
- a task :meth:`~Storage.fetch`\\ es its own checkpoint into a folder of its node and pushes every
  checkpoint it writes (:func:`safe_rl.training.train_lanes`'s ``on_checkpoint``), so that a
  retry on another node, or a ``--resume`` anywhere, continues from it.

A file reaches the URI whole: it is uploaded under a temporary name and then moved into place.
What is copied is data only and stays inside ``--out``: a name with ``..`` or a link is skipped,
and so are other uploads' temporary files. An I/O error is a :class:`StorageError` naming the URI.

Examples:
    >>> import tempfile
    >>> root = tempfile.mkdtemp()
    >>> store = Storage(f"file://{root}/out")
    >>> path = store.local / "a" / "records.npz"
    >>> path.parent.mkdir(parents=True)
    >>> _ = path.write_bytes(b"x")
    >>> store.push(path)
    >>> import pathlib
    >>> (pathlib.Path(root) / "out" / "a" / "records.npz").read_bytes()
    b'x'
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
import uuid
from pathlib import Path, PurePosixPath

log = logging.getLogger(__name__)

#: files only the task that trains them writes: the driver neither pulls nor pushes them
TASK_FILES = ("checkpoint.pt",)
#: how an upload or download in progress ends its name (never copied)
PARTIAL = ".partial"


class StorageError(RuntimeError):
    """Reading or writing ``--out`` failed (the message names the URI and the file)."""


def is_uri(out: str | Path) -> bool:
    """Whether ``out`` names a URI (``scheme://...``) rather than a folder."""
    return "://" in str(out)


class Storage:
    """A suite's ``--out``: a folder, or a :mod:`pyarrow.fs` URI mirrored by a local folder.

    Args:
        out: the folder or URI.
        local: the local folder that mirrors a URI (default: a new temporary folder, removed by
            :meth:`close` or at the end of a ``with`` block); for a plain folder, the folder
            itself is local and ``local`` must be left out.
    """

    def __init__(self, out: str | Path, local: str | Path | None = None) -> None:
        self.out = str(out)
        if not self.out.strip():
            raise ValueError("--out must name a folder or a URI, got ''")
        if not is_uri(out):
            if local is not None:
                raise ValueError("a folder is its own local copy; pass local only with a URI")
            self.fs, self.root, self._own_mirror = None, None, False
            self.local = Path(out)
            return
        self.fs, root = _open_uri(self.out)
        self.root = PurePosixPath(root)
        self._own_mirror = local is None
        self.local = Path(local) if local is not None else Path(tempfile.mkdtemp(prefix="safe_rl-out-"))

    @classmethod
    def of(cls, out: "str | Path | Storage") -> "Storage":
        """``out`` itself if it is a :class:`Storage`, else the storage it names."""
        return out if isinstance(out, Storage) else cls(out)

    def for_task(self, path: Path) -> tuple[str, str | None]:
        """How a task on any node reaches the local ``path``: ``(path relative to the URI, URI)``,
        or ``(path, None)`` for a folder."""
        if not self.remote:
            return str(path), None
        return str(Path(path).resolve().relative_to(self.local.resolve())), self.spec()

    def close(self) -> None:
        """Remove the temporary mirror this object made (the URI keeps every file)."""
        if self.remote and self._own_mirror:
            shutil.rmtree(self.local, ignore_errors=True)

    def __enter__(self) -> "Storage":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def remote(self) -> bool:
        """Whether the files live at a URI (and :attr:`local` is a mirror)."""
        return self.fs is not None

    def spec(self) -> str | None:
        """What a task needs to reach the same storage: the URI, or ``None`` for a folder."""
        return self.out if self.remote else None

    def __str__(self) -> str:
        return self.out

    # ---- paths -----------------------------------------------------------------------------------
    def _remote_path(self, path: Path) -> str:
        rel = Path(path).resolve().relative_to(self.local.resolve())
        return str(self.root.joinpath(*rel.parts))

    def _info(self, remote_path: str):
        try:
            return self.fs.get_file_info(remote_path)
        except OSError as err:
            raise StorageError(f"--out {self.out}: cannot reach it ({err})") from None

    def _local_target(self, remote_path: str) -> Path | None:
        """Where the URI's file ``remote_path`` goes in :attr:`local`, or ``None`` for one that must
        not be copied: outside ``--out`` (a ``..``, a link on a local filesystem) or a partial upload."""
        import pyarrow.fs

        try:
            rel = PurePosixPath(remote_path).relative_to(self.root)
        except ValueError:
            return None
        if not rel.parts or any(part in ("", ".", "..") for part in rel.parts) or rel.name.endswith(PARTIAL):
            return None
        if isinstance(self.fs, pyarrow.fs.LocalFileSystem):  # a link could lead anywhere on this machine
            here = Path(str(self.root))
            for part in rel.parts:
                here = here / part
                if os.path.islink(here):
                    return None
        return self.local.joinpath(*rel.parts)

    # ---- copies ----------------------------------------------------------------------------------
    def pull(self) -> None:
        """Copy the URI's files (all but :data:`TASK_FILES`) into :attr:`local`; nothing for a folder."""
        import pyarrow.fs

        if not self.remote:
            return
        top = self._info(str(self.root))
        if top.type == pyarrow.fs.FileType.NotFound:
            return
        if top.type != pyarrow.fs.FileType.Directory:
            raise ValueError(f"--out {self.out} is a file, not a folder")
        selector = pyarrow.fs.FileSelector(str(self.root), recursive=True)
        try:
            infos = self.fs.get_file_info(selector)
        except OSError as err:
            raise StorageError(f"--out {self.out}: cannot list it ({err})") from None
        for info in infos:
            if info.type != pyarrow.fs.FileType.File or PurePosixPath(info.path).name in TASK_FILES:
                continue
            target = self._local_target(info.path)
            if target is None:
                log.warning("--out %s: not copying %s (a link, a name outside the folder or a partial upload)",
                            self.out, info.path)
                continue
            self._download(info.path, target)

    def fetch(self, path: Path) -> bool:
        """Copy the URI's file for the local ``path`` (e.g. a checkpoint) there; ``False`` if it
        has none. For a folder: whether ``path`` exists."""
        import pyarrow.fs

        if not self.remote:
            return Path(path).is_file()
        remote = self._remote_path(path)
        if self._info(remote).type != pyarrow.fs.FileType.File or self._local_target(remote) is None:
            return False
        self._download(remote, Path(path))
        return True

    def push(self, *paths: Path) -> None:
        """Upload each local file (under :attr:`local`) to the URI, whole; nothing for a folder."""
        if not self.remote:
            return
        for path in paths:
            remote = self._remote_path(path)
            parent = str(PurePosixPath(remote).parent)
            partial = f"{parent}/.{PurePosixPath(remote).name}.{uuid.uuid4().hex}{PARTIAL}"
            try:
                self.fs.create_dir(parent, recursive=True)
                with open(path, "rb") as src, self.fs.open_output_stream(partial) as dst:
                    while chunk := src.read(1 << 20):
                        dst.write(chunk)
                self.fs.move(partial, remote)
            except OSError as err:
                raise StorageError(f"--out {self.out}: cannot write {remote} ({err})") from None

    def push_all(self) -> None:
        """Upload every local file but :data:`TASK_FILES` (e.g. a suite's tables and figures)."""
        if self.remote:
            self.push(*(p for p in sorted(self.local.rglob("*"))
                        if p.is_file() and not p.is_symlink() and p.name not in TASK_FILES
                        and not p.name.endswith(PARTIAL)))

    def _download(self, remote: str, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_name(f".{path.name}.{uuid.uuid4().hex}{PARTIAL}")
        try:
            with self.fs.open_input_stream(remote) as src, open(partial, "wb") as dst:
                while chunk := src.read(1 << 20):
                    dst.write(chunk)
        except OSError as err:
            partial.unlink(missing_ok=True)
            raise StorageError(f"--out {self.out}: cannot read {remote} ({err})") from None
        partial.replace(path)


def _open_uri(uri: str):
    """``(pyarrow filesystem, path)`` of ``uri``: pyarrow's own filesystems first, then fsspec's."""
    import pyarrow
    import pyarrow.fs

    try:
        return pyarrow.fs.FileSystem.from_uri(uri)
    except (pyarrow.ArrowInvalid, pyarrow.ArrowNotImplementedError, OSError, ValueError) as err:
        first = err
    try:
        import fsspec

        fs, path = fsspec.core.url_to_fs(uri)
    except (ImportError, ValueError, OSError) as err:
        raise ValueError(f"--out {uri}: not a storage URI pyarrow.fs or fsspec opens ({first}; {err})") from None
    return pyarrow.fs.PyFileSystem(pyarrow.fs.FSSpecHandler(fs)), path
