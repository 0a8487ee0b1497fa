"""The kill-and-resume harness of tests/test_kill_resume.py.

A job is a command whose outputs go to one folder. The reference is an
uninterrupted run into that folder, which is then renamed aside, so that
every later run writes to the same absolute path (paths stored in the
outputs, and link targets, are the same in both). A trial then starts the
command in a subprocess, waits until the job holds its lock file (it has
started its work), sends SIGKILL to the whole process group (workers too)
after a seeded random delay, checks what the kill left, starts the same
command again, and so on; after the last kill it runs to the end and the
folder is compared with the reference.

What a kill may leave: files that are not in the reference (partial
results a job keeps for its resume, such as refine's chunks), files
identical to the reference's, and temp files of rote's atomic writes
(hidden ``.*.tmp``, never a finished file's name). A file under a finished name that differs
from the reference's is a partial file that a resume would take for a
finished one: a failure. After the final run the two folders must hold the
same files (temp files and lock files included: none may be left), each
byte-identical, except the job's :class:`Volatile` files: each names the
reason it may differ and either a mask (the part that may differ is cut
out, the rest compared byte for byte) or none (not compared, only present
in both).

With ``concurrent``, the first run of a job is stopped (SIGSTOP) once it
holds its lock, the same command is started beside it and must be refused
with the folder and the holder's pid named; the holder then goes on.
"""

from __future__ import annotations

import fnmatch
import hashlib
import json
import os
import re
import resource
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from rote.utils.lockfile import LOCK_NAME, is_temp_file


@dataclass
class Volatile:
    pattern: str  # fnmatch pattern of the path relative to the output folder
    reason: str
    mask: Callable[[bytes], bytes] | None = None  # None: not compared


@dataclass
class Job:
    name: str
    argv: list  # the command after the interpreter: ["-m", "rote", ...] or ["-c", ...]
    out: Path  # the output folder that is compared
    lock: Path  # the lock file the job holds while it works
    volatile: list = field(default_factory=list)
    cwd: Path | None = None


@dataclass
class Figures:
    """What one job's trials did, for docs/reliability.md."""

    job: str
    kills: int = 0  # SIGKILLs that landed (the job was still running)
    missed: int = 0  # runs that finished before their kill time
    resumes: int = 0  # runs started on a folder a kill left
    chains: int = 0  # kill-and-resume sequences, each compared with the reference
    files: int = 0  # files compared per chain (masked ones included)
    differences: int = 0
    partial: int = 0  # files under a finished name that differed at a kill
    temp_left: int = 0  # temp files left by kills (never a finished name)
    refused: int = 0  # concurrent second runs refused
    reference_s: float = 0.0
    reference_cpu_s: float = 0.0
    wall_s: float = 0.0  # the whole test: reference, trials, comparisons
    cpu_s: float = 0.0  # CPU time of this process and its subprocesses over the same span
    excluded: dict = field(default_factory=dict)  # pattern -> reason


def cpu_seconds() -> float:
    """CPU time of this process and of its finished subprocesses."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


# --------------------------------------------------------------------------- masks


def json_without(*keys) -> Callable[[bytes], bytes]:
    """A JSON document without `keys` at any depth."""

    def drop(obj):
        if isinstance(obj, dict):
            return {k: drop(v) for k, v in obj.items() if k not in keys}
        if isinstance(obj, list):
            return [drop(v) for v in obj]
        return obj

    return lambda data: json.dumps(drop(json.loads(data))).encode()


def jsonl_without(*keys, events=()) -> Callable[[bytes], bytes]:
    """A JSON-lines log without `keys` and without the records whose
    "event" is one of `events`."""
    one = json_without(*keys)

    def mask(data: bytes) -> bytes:
        lines = [line for line in data.splitlines() if line.strip()]
        kept = [one(line) for line in lines if json.loads(line).get("event") not in events]
        return b"\n".join(kept)

    return mask


def lines_without(pattern: str) -> Callable[[bytes], bytes]:
    rx = re.compile(pattern.encode())
    return lambda data: b"\n".join(line for line in data.splitlines() if not rx.search(line))


# --------------------------------------------------------------------------- folder contents


def _volatile_of(job: Job, rel: str) -> Volatile | None:
    return next((v for v in job.volatile if fnmatch.fnmatchcase(rel, v.pattern)), None)


def contents(job: Job, root: Path) -> tuple[dict, list]:
    """({relative path: digest}, [temp and lock files]) of a folder; links
    are compared by their target, masked files by what the mask keeps, and
    a file excluded outright only by its presence."""
    digests, stray = {}, []
    for dirpath, dirs, files in os.walk(root):
        base = Path(dirpath)
        names = files + [d for d in dirs if (base / d).is_symlink()]
        for name in names:
            path = base / name
            rel = path.relative_to(root).as_posix()
            if is_temp_file(name) or name == LOCK_NAME:
                stray.append(rel)
                continue
            if path.is_symlink():
                digests[rel] = "link:" + os.readlink(path)
                continue
            vol = _volatile_of(job, rel)
            if vol is not None and vol.mask is None:
                digests[rel] = "excluded"
                continue
            data = path.read_bytes()
            if vol is not None:
                data = vol.mask(data)
            digests[rel] = hashlib.sha256(data).hexdigest()
    return digests, stray


def partial_files(job: Job, left: dict, reference: dict) -> list:
    """Files a kill left under a finished name whose content is not the finished one's."""
    return sorted(
        rel for rel, d in left.items() if rel in reference and _volatile_of(job, rel) is None and d != reference[rel]
    )


def differences(now: dict, stray: list, reference: dict) -> list:
    out = [f"missing: {r}" for r in sorted(set(reference) - set(now))]
    out += [f"extra: {r}" for r in sorted(set(now) - set(reference))]
    out += [f"differs: {r}" for r in sorted(set(now) & set(reference)) if now[r] != reference[r]]
    out += [f"left behind: {r}" for r in stray]
    return out


# --------------------------------------------------------------------------- runs


def start(job: Job, log: Path) -> subprocess.Popen:
    # A session of its own: the kill reaches the job's worker processes too.
    with open(log, "ab") as f:
        return subprocess.Popen(
            [sys.executable, *job.argv], cwd=job.cwd, stdout=f, stderr=subprocess.STDOUT, start_new_session=True
        )


def wait_for_lock(job: Job, proc: subprocess.Popen, timeout: float = 300.0) -> bool:
    """True once the job holds its lock; False if it ended first."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if job.lock.is_file():
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.02)
    raise TimeoutError(f"{job.name}: no lock file {job.lock} after {timeout:.0f} s")


def kill_group(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait()


def run_to_end(job: Job, log: Path, timeout: float = 600.0) -> None:
    proc = start(job, log)
    try:
        rc = proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        kill_group(proc)
        raise
    if rc != 0:
        raise AssertionError(f"{job.name}: exit status {rc}\n{log.read_text(errors='replace')[-4000:]}")


def reference(job: Job, run: Callable[[], None], figures: Figures) -> dict:
    """Run the job uninterrupted (`run`, in this process or not), rename its
    folder aside and return its contents."""
    if job.out.exists():
        shutil.rmtree(job.out)
    t0, c0 = time.perf_counter(), cpu_seconds()
    run()
    figures.reference_s, figures.reference_cpu_s = time.perf_counter() - t0, cpu_seconds() - c0
    ref, stray = contents(job, job.out)
    assert not stray, f"{job.name}: the uninterrupted run left {stray}"
    aside = job.out.with_name(job.out.name + ".reference")
    if aside.exists():
        shutil.rmtree(aside)
    job.out.rename(aside)
    figures.files = len(ref)
    figures.excluded = {v.pattern: v.reason for v in job.volatile}
    return ref


def check_refused(job: Job, holder: subprocess.Popen) -> None:
    """A second run of the same command while `holder` holds the folder
    (stopped meanwhile, so that it cannot finish first): refused with the
    folder and the holder's pid named."""
    os.killpg(holder.pid, signal.SIGSTOP)
    try:
        second = subprocess.run([sys.executable, *job.argv], cwd=job.cwd, capture_output=True, text=True, timeout=600)
    finally:
        os.killpg(holder.pid, signal.SIGCONT)
    assert second.returncode == 2, f"{job.name}: second run exit status {second.returncode}\n{second.stderr}"
    assert "in use by another rote run" in second.stderr and f"pid {holder.pid}" in second.stderr, second.stderr


def trials(
    job: Job,
    ref: dict,
    *,
    kills: int,
    rng: np.random.Generator,
    figures: Figures,
    logs: Path,
    concurrent: bool = False,
    window: tuple = (0.02, 1.0),
) -> None:
    """`kills` landed SIGKILLs, each at a random moment of a run (uniform
    over `window`, a share of the reference's duration, from the moment the
    job holds its lock); a run that finishes first ends its chain, which is
    then compared and a new one started."""
    logs.mkdir(parents=True, exist_ok=True)
    landed = 0
    fresh = True
    scale = figures.reference_s  # how long a whole run works; corrected by the first fresh run that ends
    for _ in range(4 * kills + 8):
        if fresh and job.out.exists():
            shutil.rmtree(job.out)
        if landed == kills and not fresh:
            run_to_end(job, logs / f"{job.name}.log")
            figures.resumes += 1
            _compare(job, ref, figures)
            return
        log = logs / f"{job.name}.log"
        proc = start(job, log)
        if not fresh:
            figures.resumes += 1
        was_fresh, fresh = fresh, False
        locked_at = time.monotonic()
        if wait_for_lock(job, proc):
            if concurrent and figures.refused == 0:
                check_refused(job, proc)
                figures.refused += 1
            locked_at = time.monotonic()
            kill_at = locked_at + rng.uniform(*window) * scale
            try:
                proc.wait(timeout=max(0.0, kill_at - time.monotonic()))
            except subprocess.TimeoutExpired:
                kill_group(proc)
                landed += 1
                figures.kills += 1
                _after_kill(job, ref, figures)
                continue
        if proc.wait() != 0:
            raise AssertionError(
                f"{job.name}: exit status {proc.returncode}\n{log.read_text(errors='replace')[-4000:]}"
            )
        if was_fresh:  # the machine is faster than when the reference ran
            scale = min(scale, time.monotonic() - locked_at)
        figures.missed += 1
        _compare(job, ref, figures)
        fresh = True  # a finished chain: the next kill starts from an empty folder
    raise AssertionError(
        f"{job.name}: {figures.missed} runs finished before their kill time; {landed} of {kills} kills landed"
    )


def _after_kill(job: Job, ref: dict, figures: Figures) -> None:
    left, stray = contents(job, job.out) if job.out.exists() else ({}, [])
    bad = partial_files(job, left, ref)
    figures.partial += len(bad)
    figures.temp_left += sum(1 for s in stray if is_temp_file(Path(s).name))
    assert not bad, f"{job.name}: after a kill, files under a finished name differ from the finished ones: {bad}"


def _compare(job: Job, ref: dict, figures: Figures) -> None:
    now, stray = contents(job, job.out)
    diff = differences(now, stray, ref)
    figures.chains += 1
    figures.differences += len(diff)
    assert not diff, f"{job.name}: the resumed output differs from the uninterrupted run's:\n" + "\n".join(diff[:40])


def record(figures: Figures) -> None:
    """Append the figures to $ROTE_KILL_REPORT (a JSON-lines file), if set."""
    path = os.environ.get("ROTE_KILL_REPORT")
    if path:
        with open(path, "a", encoding="utf-8") as f:
            f.write(json.dumps(figures.__dict__) + "\n")
