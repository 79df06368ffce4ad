"""One run per workdir: an exclusive OS file lock on ``<workdir>/run.lock`` for the run's whole life.

``flock(2)`` locks die with the process that holds them, so a run killed with ``kill -9`` (or by
the OOM killer, or a power loss) leaves no stale lock: the next run takes it at once. The lock
file stays (removing it would race a run that is opening it) and holds the holder's PID, host,
start time and command as JSON, so a second run can say who holds the workdir. Reading commands
(``reefmap status``, ``report``, ``export``) never take it.

On a network file system (NFS, SMB, sshfs, ...) ``flock`` may be local to each client or not
work at all: the lock is still taken, with a warning that it may not stop a run on another host.
"""
from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import logging
import os
import socket
import threading
import time
from pathlib import Path
from typing import Iterator

from storage.errors import ReefMapError

logger = logging.getLogger(__name__)

LOCK_NAME = "run.lock"
NETWORK_FS = ("nfs", "nfs4", "cifs", "smb3", "smbfs", "fuse.sshfs", "9p", "afs", "ceph", "glusterfs", "lustre",
              "fuse.s3fs", "fuse.gcsfuse")

_held: dict[str, tuple[int, int]] = {}   # resolved workdir -> (fd, depth): this process's locks (re-entrant)
_guard = threading.Lock()


class WorkdirLocked(ReefMapError):
    """Another run holds the workdir."""

    def __init__(self, workdir: Path, holder: dict):
        self.workdir, self.holder = workdir, holder
        who = (f"PID {holder.get('pid', '?')} on host {holder.get('host', '?')}, started "
               f"{holder.get('started', '?')}" + (f" ({holder['command']})" if holder.get("command") else ""))
        super().__init__(f"workdir {workdir} is in use by another run: {who}. Nothing was touched. Wait for it "
                         f"to finish (reefmap status --workdir {workdir} shows its progress), or stop it; a run that "
                         "died leaves no lock behind")


def filesystem_type(path: Path) -> str:
    """The type of the file system ``path`` lies on (/proc/mounts, longest mount point), "" if unknown."""
    try:
        mounts = Path("/proc/mounts").read_text().splitlines()
    except OSError:
        return ""
    p, best, kind = str(Path(path).resolve()), -1, ""
    for line in mounts:
        parts = line.split()
        if len(parts) >= 3:
            mnt = parts[1].replace("\\040", " ")
            if (p == mnt or p.startswith(mnt.rstrip("/") + "/")) and len(mnt) > best:
                best, kind = len(mnt), parts[2]
    return kind


def holder_of(workdir: Path) -> dict:
    """What the lock file says of its holder ({} when there is none or it is unreadable)."""
    try:
        return json.loads((Path(workdir) / LOCK_NAME).read_text() or "{}")
    except (OSError, ValueError):
        return {}


def is_locked(workdir: Path) -> bool:
    """Whether a run (of any process, this one included) holds the workdir now."""
    p = Path(workdir) / LOCK_NAME
    if not p.is_file():
        return False
    if str(Path(workdir).resolve()) in _held:
        return True
    fd = os.open(p, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except OSError as e:
        if e.errno in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
            return True
        raise
    finally:
        os.close(fd)
    return False


@contextlib.contextmanager
def workdir_lock(workdir: Path, command: str = "") -> Iterator[None]:
    """Hold the workdir's lock for the block; raise :class:`WorkdirLocked` at once (no waiting) when
    another process holds it. Re-entrant within a process (``reefmap run`` takes it before setting up
    Prefect, the flow again around the run)."""
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    key = str(workdir.resolve())
    with _guard:
        if key in _held:
            fd, depth = _held[key]
            _held[key] = (fd, depth + 1)
            nested = True
        else:
            nested = False
    if nested:
        try:
            yield
        finally:
            with _guard:
                fd, depth = _held[key]
                _held[key] = (fd, depth - 1)
        return
    fd = os.open(workdir / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as e:
        os.close(fd)
        if e.errno in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
            raise WorkdirLocked(workdir, holder_of(workdir)) from None
        raise
    fs = filesystem_type(workdir)
    if fs in NETWORK_FS:
        logger.warning("workdir %s is on a network file system (%s): its lock may not stop a second run started "
                       "on another host; start one run per workdir", workdir, fs)
    info = {"pid": os.getpid(), "host": socket.gethostname(), "command": command,
            "started": time.strftime("%Y-%m-%d %H:%M:%S %z")}
    os.ftruncate(fd, 0)
    os.pwrite(fd, json.dumps(info).encode(), 0)
    with _guard:
        _held[key] = (fd, 1)
    try:
        yield
    finally:
        with _guard:
            _held.pop(key, None)
        try:
            os.ftruncate(fd, 0)
        finally:
            os.close(fd)   # closing the last descriptor releases the lock
