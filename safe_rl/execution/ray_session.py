"""A session with Ray: local Ray started, or a running cluster joined; and what a worker needs of
the driver to build its systems.

Ray runs locally by default (``ray.init`` with this machine's cores: nothing to start by hand; a
``$TMPDIR`` too long for Ray's Unix socket paths moves its sessions to a short folder under
``/tmp``, with a warning); ``address`` joins a running cluster (``"auto"``, ``"HOST:PORT"`` or
``"ray://host:10001"``), after checking that something answers there.
"""

from __future__ import annotations

import logging
import os
import sys
import tempfile

log = logging.getLogger(__name__)


def connect(address: str | None = None, cpus: int | None = None) -> dict:
    """Start local Ray (``cpus`` cores, default all) or join the cluster at ``address``.

    Reuses a Ray this process has already started. Returns the cluster's resources.
    """
    import ray

    check_workers(cpus)
    if address:
        _check_reachable(address)
    if not ray.is_initialized():
        kwargs = {"include_dashboard": False, "logging_level": logging.WARNING, "log_to_driver": True}
        if address:
            if cpus is not None:
                raise ValueError("--workers sets the cores of a local Ray; a cluster has its own (drop --address "
                                 "or --workers)")
            try:
                ray.init(address=address, **kwargs)
            except (ConnectionError, RuntimeError, ValueError) as err:
                raise ValueError(f"--address {address}: cannot join a Ray cluster ({err})") from None
        else:
            cores = cpus or os.cpu_count() or 1
            temp_dir = _short_ray_temp_dir()
            if temp_dir is not None:
                kwargs["_temp_dir"] = temp_dir
            # "local": a Ray of this process's own, never a cluster `ray start` left on this machine;
            # a small object store: results are a few MB of records
            ray.init(address="local", num_cpus=cores, object_store_memory=100 * 1024**2, **kwargs)
    return ray.cluster_resources()


def check_workers(workers: int | None) -> None:
    """``ValueError`` (naming ``--workers``) unless ``workers`` is ``None`` or an integer >= 1: a
    count of 0 must not fall through to "every core".

    Examples:
        >>> check_workers(0)
        Traceback (most recent call last):
        ...
        ValueError: --workers must be an integer >= 1, got 0
    """
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise ValueError(f"--workers must be an integer >= 1, got {workers!r}")


#: the longest path a Unix socket may have (``sun_path`` holds 108 bytes on Linux, 104 on macOS,
#: one of them the terminating zero)
AF_UNIX_PATH_MAX = 103 if sys.platform == "darwin" else 107
#: the longest socket path local Ray makes below its temp root (``ray/<session>/sockets/<name>``, the
#: session named by date, time, microseconds and pid; room left for a numbered suffix)
_RAY_SOCKET_TAIL = os.path.join("ray", "session_2000-01-01_00-00-00_000000_4194304", "sockets", "plasma_store.99")


def _ray_temp_root() -> str:
    """The folder local Ray keeps its sessions under when nothing is passed: ``$RAY_TMPDIR``, else
    ``$TMPDIR`` (on Linux), else ``/tmp``."""
    if os.environ.get("RAY_TMPDIR"):
        return os.environ["RAY_TMPDIR"]
    if sys.platform.startswith("linux") and os.environ.get("TMPDIR"):
        return os.environ["TMPDIR"]
    return "/tmp"


def _short_ray_temp_dir() -> str | None:
    """``None`` where local Ray's socket paths fit below :func:`_ray_temp_root`; else a short folder
    under ``/tmp`` for Ray's sessions (with a warning), so that a long ``$TMPDIR`` does not make
    ``ray.init`` fail on the socket path limit.

    The folder is this user's ``/tmp/safe_rl-ray-<uid>`` (reused, as Ray reuses ``/tmp/ray``) if
    it is a directory this user owns (not a link: another user cannot plant it), else a fresh
    one; one line naming the variable if ``/tmp`` cannot hold either. (Ray opens the folder's
    permissions to every user, as it does for ``/tmp/ray``.)
    """
    import contextlib
    import stat

    root = _ray_temp_root()
    if sys.platform == "win32" or len(os.path.join(root, _RAY_SOCKET_TAIL).encode()) <= AF_UNIX_PATH_MAX:
        return None
    variable = "RAY_TMPDIR" if os.environ.get("RAY_TMPDIR") else "TMPDIR"
    folder = f"/tmp/safe_rl-ray-{os.getuid()}"
    try:
        with contextlib.suppress(FileExistsError):
            os.mkdir(folder, 0o700)
        info = os.lstat(folder)  # not a link, not someone else's
        if not (stat.S_ISDIR(info.st_mode) and info.st_uid == os.getuid()):
            folder = tempfile.mkdtemp(prefix="safe_rl-ray-", dir="/tmp")
    except OSError as err:
        raise ValueError(f"${variable} ({len(root.encode())} bytes) is too long for the socket paths of local Ray "
                         f"(at most {AF_UNIX_PATH_MAX} bytes each) and /tmp cannot hold a shorter folder "
                         f"({err.strerror or err}); set {variable} to a shorter folder") from None
    log.warning("$%s is too long for the socket paths of local Ray; its sessions go under %s", variable, folder)
    return folder


def _check_reachable(address: str, seconds: float = 5.0) -> None:
    """A one-line error for a ``host:port`` (or ``ray://host:port``) nothing answers at, instead of
    Ray's minutes of retries. ``auto`` is left to Ray (it finds a cluster started on this machine)."""
    import socket

    target = address.removeprefix("ray://")
    host, sep, port = target.rpartition(":")
    if not sep or not port.isdigit():
        if address != "auto":
            raise ValueError(f"--address {address}: expected auto, HOST:PORT or ray://HOST:PORT")
        return
    try:
        socket.create_connection((host, int(port)), timeout=seconds).close()
    except OSError as err:
        raise ValueError(f"--address {address}: no Ray cluster answers there ({err.strerror or err})") from None


def worker_context(system_names) -> tuple[list[str], dict[str, bytes]]:
    """What a Ray worker needs of the driver to build its systems: the driver's import path and
    its registered factories of ``system_names``, pickled (see :func:`prepare_worker`)."""
    from ray import cloudpickle

    from safe_rl.systems.registry import SYSTEMS

    return list(sys.path), {name: cloudpickle.dumps(SYSTEMS[name]) for name in set(system_names) if name in SYSTEMS}


def prepare_worker(driver_path: list[str], systems: dict[str, bytes]) -> None:
    """In a Ray worker: the driver's import path, then its plug-in systems (:func:`worker_context`).

    The factories are unpickled only once the import path is in place (a factory from a module
    beside the driver's script imports then); one that still cannot be is left to
    :func:`~safe_rl.systems.registry.resolve_system`, which names the problem.
    """
    from ray import cloudpickle

    from safe_rl.systems.registry import SYSTEMS

    for entry in driver_path:  # a system module next to the driver's script imports here too
        if entry not in sys.path:
            sys.path.append(entry)
    for name, blob in systems.items():
        if name not in SYSTEMS:
            try:
                SYSTEMS[name] = cloudpickle.loads(blob)
            except Exception as err:  # noqa: BLE001  (resolve_system names the problem, if there is one)
                log.debug("system %r not unpickled in the worker (%s); resolving it by name", name, err)
