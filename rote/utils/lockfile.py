"""One run per output folder.

A job holds ``FOLDER/.rote.lock`` while it writes into FOLDER. The file
names the holder (pid, host, the process's start time, the command line);
a second run that finds a live holder is refused with
:class:`FolderInUse`. A lock whose holder is dead (a killed run) is taken
over, and the temp files the dead run left (rote writes every file as a
hidden ``.NAME.*.tmp`` renamed into place) are removed at that moment:
no other run can be writing there. A holder on another host cannot be
checked and counts as live; the message says which file to delete if that
run is gone.

The same process may enter a folder it already holds (a job called from
another job): nested entries share the lock. The processes of one
``torchrun`` launch work under the lock of its rank 0 (the one writer of
their files): the other ranks take none. Acquisition and release run
under an ``flock`` of the folder itself, so two runs starting together
cannot both take over a stale lock.
"""

from __future__ import annotations

import functools
import inspect
import json
import os
import socket
import sys
import time
from contextlib import contextmanager
from pathlib import Path

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX: no guard, the pid check still applies
    fcntl = None

__all__ = ["LOCK_NAME", "FolderInUse", "folder_lock", "holds_folder_lock", "is_temp_file", "read_lock"]

LOCK_NAME = ".rote.lock"

# Lock files this process holds -> how many nested entries hold each.
_HELD: dict[Path, int] = {}


class FolderInUse(ValueError):
    """Another live run holds the folder. A ValueError, so that the command
    line reports it as a clean error."""


def is_temp_file(name: str) -> bool:
    """A temp file of rote's atomic writes (``.NAME.<random>.tmp``)."""
    return name.startswith(".") and name.endswith(".tmp")


def _launch_rank() -> int:
    """This process's rank in a torchrun launch (its RANK), 0 without one."""
    if "WORLD_SIZE" not in os.environ:
        return 0
    try:
        return int(os.environ.get("RANK", "0"))
    except ValueError:
        return 0  # torchrun sets a number; rote.training.distributed names a bad one


def _start_time(pid: int) -> str | None:
    """The process's start time in clock ticks since boot (Linux), which
    tells a reused pid from the original holder; None where unknown."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii", errors="replace") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    if fields and fields[0] in ("Z", "X"):  # dead, not yet reaped
        return "dead"
    return fields[19] if len(fields) > 19 else None


def _alive(pid, started) -> bool:
    if not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # another user's process: alive
    now = _start_time(pid)
    if now == "dead":
        return False
    return started is None or now is None or now == started


def _me() -> dict:
    return {
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "started": _start_time(os.getpid()),
        "since": time.strftime("%Y-%m-%d %H:%M:%S"),
        "command": " ".join(sys.argv),
    }


def read_lock(path) -> dict | None:
    """The holder a lock file names, or None (no file, or not a lock of
    rote's: every lock is written in one step, so a partial one is not)."""
    try:
        holder = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return holder if isinstance(holder, dict) and "pid" in holder and "host" in holder else None


@contextmanager
def _guard(folder: Path):
    """An exclusive flock of the folder for the few steps that read and
    replace its lock file."""
    if fcntl is None:
        yield
        return
    try:
        fd = os.open(folder, os.O_RDONLY)
    except FileNotFoundError:  # the job removed its own folder (refine's work folder)
        yield
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def _refusal(folder: Path, path: Path, holder: dict) -> FolderInUse:
    who = f"pid {holder['pid']} on host {holder['host']}"
    when = f", since {holder['since']}" if holder.get("since") else ""
    cmd = f" ({holder['command']})" if holder.get("command") else ""
    same_host = holder["host"] == socket.gethostname()
    hint = (
        "wait for it to finish or use another output folder"
        if same_host
        else f"it runs on another host, so it cannot be checked from here: if it is gone, delete {path}"
    )
    return FolderInUse(f"{folder} is in use by another rote run: {who}{when}{cmd}; {hint}")


def _held_by_other(path: Path) -> bool:
    holder = read_lock(path)
    if holder is None or (holder["pid"] == os.getpid() and holder["host"] == socket.gethostname()):
        return False
    return holder["host"] != socket.gethostname() or _alive(holder["pid"], holder.get("started"))


def _sweep_temp_files(folder: Path) -> int:
    """Remove the temp files a killed run left under `folder` (not through
    linked folders)."""
    removed = 0
    for dirpath, dirs, files in os.walk(folder):
        # A subfolder that another live run holds keeps its temp files.
        dirs[:] = [d for d in dirs if not _held_by_other(Path(dirpath) / d / LOCK_NAME)]
        for name in files:
            if is_temp_file(name):
                try:
                    os.unlink(os.path.join(dirpath, name))
                    removed += 1
                except FileNotFoundError:
                    pass
    return removed


def _acquire(folder: Path, path: Path) -> None:
    from rote.utils.atomic import atomic_write_text

    with _guard(folder):
        holder = read_lock(path)
        if holder is not None and _held_by_other(path):
            raise _refusal(folder, path, holder)
        atomic_write_text(path, json.dumps(_me()) + "\n")
    if holder is not None:
        n = _sweep_temp_files(folder)
        print(
            f"rote: {folder}: took over the lock of pid {holder['pid']} (no longer running)"
            + (f"; removed {n} temp file(s) it left" if n else ""),
            file=sys.stderr,
        )


def _release(folder: Path, path: Path) -> None:
    with _guard(folder):
        holder = read_lock(path)
        if holder is not None and holder["pid"] == os.getpid() and holder["host"] == socket.gethostname():
            try:
                path.unlink()
            except FileNotFoundError:
                pass


@contextmanager
def folder_lock(folder, *, name: str = LOCK_NAME):
    """Hold ``folder/name`` for the duration of the block (the folder is
    created if needed, and removed again at the end if the block left it
    empty). Raises :class:`FolderInUse` if another live run holds it."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise ValueError(f"{folder} exists and is not a folder; choose another output folder")
    created = not folder.exists()
    folder.mkdir(parents=True, exist_ok=True)
    path = Path(os.path.realpath(folder)) / name
    if path in _HELD or _launch_rank() != 0:  # a nested entry, or a rank under rank 0's lock
        _HELD.setdefault(path, 0)
        _HELD[path] += 1
        try:
            yield path
        finally:
            _HELD[path] -= 1
            if _HELD[path] <= 0:
                del _HELD[path]
        return
    _acquire(folder, path)
    _HELD[path] = 1
    try:
        yield path
    finally:
        del _HELD[path]
        _release(folder, path)
        if created:
            try:
                folder.rmdir()  # only succeeds where the block wrote nothing
            except OSError:
                pass


def holds_folder_lock(param: str = "out"):
    """Decorator: the function holds the folder lock of its argument
    `param` (an output folder) while it runs."""

    def decorate(fn):
        signature = inspect.signature(fn)

        @functools.wraps(fn)
        def locked(*args, **kwargs):
            try:
                folder = signature.bind(*args, **kwargs).arguments[param]
            except (TypeError, KeyError):
                return fn(*args, **kwargs)  # the call's own error, unlocked
            with folder_lock(folder):
                return fn(*args, **kwargs)

        return locked

    return decorate
