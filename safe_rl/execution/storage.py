"""Where a suite's or sweep's files live: a folder, or a URI every node of a cluster reaches.

``--out`` may be a plain folder (on one machine, or on a filesystem every node mounts at the same
path) or a URI that :mod:`pyarrow.fs` opens (``file://``, ``s3://``, ``gs://``, ``hdfs://``, or
any fsspec filesystem pyarrow wraps: the libraries Ray itself uses for its ``storage_path``).

Every file is read and written on a local folder, :attr:`Storage.local`, with the same checks as
always (:mod:`safe_rl.files`); a URI adds copies at the edges, never a second way of writing:

- the driver :meth:`~Storage.pull`\\ s the URI's files (checkpoints aside) into a staging folder
  before it looks at them, and :meth:`~Storage.push`\\ es each file it writes (records,
  results, tables) as soon as it is written;
- a task :meth:`~Storage.fetch`\\ es its own checkpoint into a folder of its node and pushes every
  checkpoint it writes (:func:`safe_rl.training.train_lanes`'s ``on_checkpoint``), so that a
  retry on another node, or a ``--resume`` anywhere, continues from it.

A file reaches the URI whole: it is uploaded under a temporary name and then moved into place.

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

import tempfile
import uuid
from pathlib import Path, PurePosixPath

#: files only the task that trains them writes: the driver neither pulls nor pushes them
TASK_FILES = ("checkpoint.pt",)


def is_uri(out: str | Path) -> bool:
    """Whether ``out`` names a URI (``scheme://...``) rather than a folder."""
    return "://" in str(out)


class Storage:
    """A suite's ``--out``: a folder, or a :mod:`pyarrow.fs` URI mirrored by a local folder.

    Args:
        out: the folder or URI.
        local: the local folder that mirrors a URI (default: a new temporary folder); for a
            plain folder, the folder itself is local and ``local`` must be left out.
    """

    def __init__(self, out: str | Path, local: str | Path | None = None) -> None:
        self.out = str(out)
        if not self.out.strip():
            raise ValueError("--out must name a folder or a URI, got ''")
        if not is_uri(out):
            if local is not None:
                raise ValueError("a folder is its own local copy; pass local only with a URI")
            self.fs, self.root = None, None
            self.local = Path(out)
            return
        import pyarrow.fs

        try:
            self.fs, root = pyarrow.fs.FileSystem.from_uri(self.out)
        except (pyarrow.ArrowInvalid, pyarrow.ArrowNotImplementedError, OSError, ValueError) as err:
            raise ValueError(f"--out {self.out}: not a storage URI pyarrow.fs opens ({err})") from None
        self.root = PurePosixPath(root)
        self.local = Path(local) if local is not None else Path(tempfile.mkdtemp(prefix="safe_rl-out-"))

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
        import pyarrow.fs

        try:
            return self.fs.get_file_info(remote_path)
        except OSError as err:
            raise ValueError(f"--out {self.out}: cannot reach it ({err})") from None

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
        for info in self.fs.get_file_info(selector):
            if info.type != pyarrow.fs.FileType.File or PurePosixPath(info.path).name in TASK_FILES:
                continue
            rel = PurePosixPath(info.path).relative_to(self.root)
            self._download(info.path, self.local.joinpath(*rel.parts))

    def fetch(self, path: Path) -> bool:
        """Copy the URI's file for the local ``path`` (e.g. a checkpoint) there; ``False`` if it
        has none. For a folder: whether ``path`` exists."""
        import pyarrow.fs

        if not self.remote:
            return Path(path).is_file()
        remote = self._remote_path(path)
        if self._info(remote).type != pyarrow.fs.FileType.File:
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
            self.fs.create_dir(parent, recursive=True)
            partial = f"{parent}/.{PurePosixPath(remote).name}.{uuid.uuid4().hex}.partial"
            with open(path, "rb") as src, self.fs.open_output_stream(partial) as dst:
                while chunk := src.read(1 << 20):
                    dst.write(chunk)
            self.fs.move(partial, remote)

    def push_all(self) -> None:
        """Upload every local file but :data:`TASK_FILES` (e.g. a suite's tables and figures)."""
        if self.remote:
            self.push(*(p for p in sorted(self.local.rglob("*"))
                        if p.is_file() and not p.is_symlink() and p.name not in TASK_FILES))

    def _download(self, remote: str, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_name(f".{path.name}.{uuid.uuid4().hex}.partial")
        with self.fs.open_input_stream(remote) as src, open(partial, "wb") as dst:
            while chunk := src.read(1 << 20):
                dst.write(chunk)
        partial.replace(path)
