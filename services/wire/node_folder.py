"""A folder the processes of one node share (issue 36): the node's copy of the weights
(services/weights/node_weights.py) and the node's actor metrics (services/wire/node_metrics.py).

A "node" is whatever shares the folder: the processes of one machine (Ray's actors on a
node), or of one container (each has its own /dev/shm). One folder per kind, Redis (host,
port, database) and key prefix:

    <root>/teamhoi-<kind>-<uid>/<key>/
        users.lock    every process that uses the folder holds a shared lock (join_folder)

The folder is the user's own (mode 0700, checked): what is in it is trusted like the
process's own memory. Files are replaced with write_atomic (a temporary file renamed into
place), so a reader sees the old or the new content, never a torn one. The last process to
leave removes the folder (leave_folder); one whose processes all died leaves it behind until
the launcher removes it (remove_folder_if_unused) or a new process joins it (the node's
metrics remove such a folder first: remove_abandoned).
"""

from __future__ import annotations

import fcntl
import hashlib
import logging
import os
import tempfile
import time
from pathlib import Path
from urllib.parse import urlsplit

log = logging.getLogger(__name__)


def default_cache_root() -> str:
    """Shared memory where the OS has it (Linux /dev/shm), else the temporary folder."""
    return "/dev/shm" if os.path.isdir("/dev/shm") else tempfile.gettempdir()


def node_folder(kind: str, root: str | None, redis_url: str, prefix: str) -> Path:
    """The folder of one kind ("weights", "metrics"), Redis (host, port, database) and key
    prefix under `root` (None: default_cache_root()): runs that share a node but not a Redis
    never see each other's files. The password is no part of it."""
    u = urlsplit(redis_url)
    key = hashlib.sha256(f"{u.hostname}:{u.port}{u.path}|{prefix}".encode()).hexdigest()[:16]
    return Path(root or default_cache_root()) / f"teamhoi-{kind}-{os.getuid()}" / key


def private_dir(path: Path) -> None:
    """Create `path` (and its parent) owner-only, or refuse one that another user could write."""
    path.parent.parent.mkdir(parents=True, exist_ok=True)  # the root (/dev/shm, or a folder given)
    for p in (path.parent, path):
        p.mkdir(mode=0o700, exist_ok=True)
        st = p.stat()
        if st.st_uid != os.getuid() or st.st_mode & 0o077:
            raise PermissionError(
                f"node folder {p} is not this user's own with mode 0700 "
                f"(uid {st.st_uid}, mode {oct(st.st_mode & 0o777)}); remove it or set another root"
            )


def write_atomic(folder: Path, name: str, data: bytes) -> None:
    """`folder/name` = `data`, through a temporary file renamed into place."""
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, folder / name)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def try_lock(path: Path) -> int | None:
    """An exclusive lock on `path` (created owner-only), non-blocking: its fd, held until
    closed or until the process dies (the kernel releases it then); None while another
    process holds it."""
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return None
    return fd


def join_folder(folder: Path) -> int:
    """Hold a shared lock on `folder`/users.lock (returns its fd, for leave_folder). A lock
    taken on a users.lock that was removed meanwhile is retried on a new folder."""
    for _ in range(10):
        private_dir(folder)
        path = folder / "users.lock"
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
        except FileNotFoundError:  # the folder was removed after we made sure of it
            continue
        fcntl.flock(fd, fcntl.LOCK_SH)
        try:
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            return fd
        os.close(fd)
    raise RuntimeError(f"node folder {folder} keeps being removed under this process")


def leave_folder(folder: Path, fd: int) -> None:
    """Give up the shared lock join_folder took (`fd` is closed); the last user removes the folder."""
    fcntl.flock(fd, fcntl.LOCK_UN)
    remove_if_unused(folder, fd)


def remove_if_unused(folder: Path, fd: int, wait_s: float = 0.0) -> bool:
    """Remove `folder` when no process holds users.lock (`fd`, open on it, is closed here).
    users.lock goes last, so a joiner that locked it meanwhile sees it gone and starts over;
    rmdir, not rmtree: a folder a new joiner already uses stays."""
    deadline = time.monotonic() + wait_s
    try:
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:  # others still use it
                if time.monotonic() >= deadline:
                    return False
                time.sleep(0.1)
        for p in folder.iterdir():
            if p.name != "users.lock":
                p.unlink(missing_ok=True)
        (folder / "users.lock").unlink(missing_ok=True)
        try:
            folder.rmdir()
        except OSError:
            pass
        return True
    finally:
        os.close(fd)


def remove_abandoned(folder: Path) -> bool:
    """Remove `folder` if no process uses it now: what is in it was left by a node whose
    processes all died (a crash, or an earlier run on this Redis and key prefix)."""
    try:
        fd = os.open(folder / "users.lock", os.O_RDWR)
    except FileNotFoundError:
        return False
    return remove_if_unused(folder, fd)


def remove_folder_if_unused(folder: Path, wait_s: float = 5.0) -> bool:
    """Remove a node folder once no process uses it (the local launcher at the end of a run:
    Ray kills the actors, none leaves its folders). False: still in use after `wait_s`."""
    try:
        fd = os.open(folder / "users.lock", os.O_RDWR)
    except FileNotFoundError:
        return True
    removed = remove_if_unused(folder, fd, wait_s)
    if not removed:
        log.warning("node folder %s still in use after %.0f s; left in place", folder, wait_s)
    return removed
