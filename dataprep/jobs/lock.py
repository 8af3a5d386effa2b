"""One renderer per output folder: an advisory lock that names its holder.

A second ``dataprep render`` on the same ``--out`` would render every unfinished shard a second
time (the result stays correct, the compute doubles), so it is refused while the first holds the
folder. Slices of a batch array (``--task-index i --num-tasks n``) do write one folder together:
each takes the folder's lock shared and its own slice's lock exclusively, so slices run side by
side, a full run excludes them all, and the same slice started twice is refused.

``fcntl.flock`` is released by the kernel when the holder dies (kill -9 included), so a stale lock
never blocks a resume; the lock file only carries the holder's pid, host and start time for the
message. On NFS, Linux emulates flock with byte-range locks that the server arbitrates.
"""
from __future__ import annotations

import fcntl
import json
import os
import socket
import time
from contextlib import contextmanager
from pathlib import Path

LOCK_FILE = ".dataprep.jobs.lock"


class FolderBusy(RuntimeError):
    """The output folder (or this slice of it) is being rendered by another process."""


def _holder(path: Path) -> str:
    try:
        who = json.loads(path.read_text())
        since = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(who["since"]))
        return f"pid {who['pid']} on host {who['host']} (since {since})"
    except (OSError, ValueError, KeyError, TypeError):
        return "another process"


def _take(path: Path, exclusive: bool, what: str):
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, (fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH) | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise FolderBusy(f"{what} is being rendered by {_holder(path)}; wait for it to finish or stop it, "
                         "then re-run (it resumes)") from None
    if exclusive:
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "since": time.time()}).encode(), 0)
    return fd


@contextmanager
def hold(out: Path, task_index: int | None = None, num_tasks: int | None = None):
    """Hold ``out`` for one run (the whole folder, or one slice of it) until the block ends."""
    out = Path(out)
    fds = []
    try:
        if task_index is None:
            fds.append(_take(out / LOCK_FILE, True, str(out)))
        else:
            fds.append(_take(out / LOCK_FILE, False, str(out)))
            fds.append(_take(out / f"{LOCK_FILE}.slice-{task_index:04d}-of-{num_tasks:04d}", True,
                             f"slice {task_index} of {num_tasks} of {out}"))
        yield
    finally:
        for fd in fds:
            os.close(fd)
