"""Files from elsewhere read as data, and the package's own files written whole.

Configs, sweep files, records and sweep manifests come from the user or from other runs. A
directory, FIFO, socket or device is refused before anything is read (``/dev/zero`` never ends, a
FIFO blocks until someone writes), and the number of bytes read is bounded whatever size the file
reports. What the package writes for a later run to read (records, checkpoints, manifests, cache
entries) goes through :func:`write_atomically`: a reader sees the old file or the new one, never
a part. Importable without torch (the CLI checks its inputs before any work).
"""

from __future__ import annotations

import json
import os
import secrets
import stat
from pathlib import Path
from typing import BinaryIO, Callable


_FILE_KINDS = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISSOCK, "a socket"),
               (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"))


def special_file_kind(mode: int) -> str | None:
    """What a non-regular file is (``None`` for a regular file)."""
    if stat.S_ISREG(mode):
        return None
    return next((kind for test, kind in _FILE_KINDS if test(mode)), "not a regular file")


def open_regular_file(path: str | Path) -> BinaryIO:
    """``path`` opened for reading in binary, if it is a regular file; ``ValueError`` otherwise.

    Directories, FIFOs, sockets and devices are refused before anything is read (``/dev/zero``
    never ends, a FIFO blocks until someone writes). The file is opened with ``O_NONBLOCK``
    and checked again by its descriptor, so a FIFO swapped in after the first check cannot
    block either. The message names the file and what is wrong.

    Examples:
        >>> open_regular_file("/dev/zero")
        Traceback (most recent call last):
        ...
        ValueError: /dev/zero: a character device, not a regular file
    """
    try:
        kind = special_file_kind(os.stat(path).st_mode)
        if kind is None:
            fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
            try:  # what was opened, not what was looked at
                kind = special_file_kind(os.fstat(fd).st_mode)
                if kind is None:
                    return os.fdopen(fd, "rb")
            except BaseException:
                os.close(fd)
                raise
            os.close(fd)
    except OSError as err:
        raise ValueError(f"{path}: cannot read ({err.strerror or err})") from None
    raise ValueError(f"{path}: {kind}, not a regular file")


def read_regular_file(path: str | Path, max_bytes: int) -> bytes:
    r"""The bytes of the regular file ``path`` (:func:`open_regular_file`), at most ``max_bytes``.

    A longer file is refused after reading ``max_bytes + 1`` bytes, whatever size it reports.

    Examples:
        >>> import tempfile
        >>> with tempfile.NamedTemporaryFile(suffix=".yaml") as fh:
        ...     _ = fh.write(b"runs: 3\n")
        ...     fh.flush()
        ...     read_regular_file(fh.name, 100)
        b'runs: 3\n'
    """
    with open_regular_file(path) as fh:
        try:
            data = fh.read(max_bytes + 1)
        except OSError as err:
            raise ValueError(f"{path}: cannot read ({err.strerror or err})") from None
    if len(data) > max_bytes:
        raise ValueError(f"{path}: larger than {max_bytes:,} bytes")
    return data


def write_atomically(path: str | Path, write: Callable[[BinaryIO], object], *, mode: int = 0o666) -> None:
    """Write ``path`` whole: ``write(fh)`` fills a new file beside it, which then replaces ``path``.

    An interruption (an error in ``write``, ``kill -9``, a full disk) leaves ``path`` as it was;
    the temporary file, named ``.tmp-*`` in the same folder, is removed on an error. The new file
    is created with ``mode`` less the umask, as ``open`` creates one.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> folder = Path(tempfile.mkdtemp())
        >>> write_atomically(folder / "a.txt", lambda fh: fh.write(b"new"))
        >>> def broken(fh):
        ...     fh.write(b"half")
        ...     raise OSError("disk full")
        >>> write_atomically(folder / "a.txt", broken)
        Traceback (most recent call last):
        ...
        OSError: disk full
        >>> (folder / "a.txt").read_bytes(), sorted(p.name for p in folder.iterdir())
        (b'new', ['a.txt'])
    """
    path = Path(path)
    tmp = path.with_name(f".tmp-{path.stem}-{secrets.token_hex(8)}{path.suffix}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), mode)
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
        os.replace(tmp, path)
    finally:
        if os.path.lexists(tmp):
            os.unlink(tmp)


def write_json(path: str | Path, data) -> None:
    """``data`` as indented JSON, written whole (:func:`write_atomically`); NaN and infinity are
    refused (standard JSON has neither), anything else unknown is written as its text."""
    text = json.dumps(data, indent=1, default=str, allow_nan=False) + "\n"
    write_atomically(path, lambda fh: fh.write(text.encode()))
