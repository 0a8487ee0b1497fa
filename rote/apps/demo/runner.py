"""A stage runner: the stages of a job, each computed once into its own
cache folder and reused by every later run whose settings it did not see
change.

A :class:`Stage` has a name, the names of the stages it reads, the settings
it reads and a function that computes it. Its key (:func:`stage_keys`) is a
digest of its name, its settings and the keys of the stages it reads, so a
changed setting gives new folders to exactly the stages that depend on it.
A stage computes into ``CACHE/<name>-<key>/`` and is finished when its
``stage.json`` (the timing record, written atomically, last) exists; an
interrupted stage runs again in the same folder, where its function finds
the parts it had finished.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from rote.utils.atomic import atomic_write_text


@dataclass
class Stage:
    name: str
    deps: tuple
    settings: dict
    run: Callable  # run(ctx: Context, folder: Path) -> dict (what stage.json records)


@dataclass
class Context:
    """What a stage function sees: the settings, the folders of finished
    stages, the device, whether to show progress."""

    settings: dict
    folders: dict = field(default_factory=dict)
    device: str | None = None
    progress: bool = True

    def data(self, stage: str) -> Path:
        return self.folders[stage] / "data"


def digest(obj) -> str:
    """A short hash of a JSON-able object (keys sorted; other values by str)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:12]


def stage_keys(stages: list[Stage]) -> dict:
    keys = {}
    for st in stages:
        keys[st.name] = digest({"stage": st.name, "settings": st.settings, "inputs": {d: keys[d] for d in st.deps}})
    return keys


def cpu_seconds() -> float:
    """User and system time of this process and of its finished children."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def say(msg: str) -> None:
    print(msg, flush=True)


def default_device() -> str:
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def needed(stages: list[Stage], only=None, redo=()) -> list[Stage]:
    """The stages to run, in order: those in `only` and the stages they read
    (all of them without `only`). A name in `only` or `redo` that is not a
    stage is a ValueError."""
    by_name = {st.name: st for st in stages}
    for name in list(only or ()) + list(redo):
        if name not in by_name:
            raise ValueError(f"unknown stage {name!r}; stages: {', '.join(by_name)}")
    wanted = set(by_name)
    if only:
        wanted = set()
        todo = list(only)
        while todo:
            n = todo.pop()
            if n not in wanted:
                wanted.add(n)
                todo.extend(by_name[n].deps)
    return [st for st in stages if st.name in wanted]


def run_stages(cache: Path, stages: list[Stage], ctx: Context, *, only=None, redo=()) -> dict:
    """Run (or reuse) the stages that `only` needs (:func:`needed`) in
    folders under `cache`; `redo`: stages whose folders are deleted and
    computed again. Returns {name: the stage's record}, with "status"
    "ran" or "reused"; `ctx.folders` gains every stage's folder."""
    keys = stage_keys(stages)
    plan = needed(stages, only, redo)
    cache.mkdir(parents=True, exist_ok=True)
    records = {}
    for i, st in enumerate(plan, 1):
        folder = cache / f"{st.name}-{keys[st.name]}"
        ctx.folders[st.name] = folder
        step = f"[{i}/{len(plan)}] {st.name}"
        if st.name in redo and folder.exists():
            shutil.rmtree(folder)
        records[st.name] = reused(folder, step) or run_stage(st, keys, folder, ctx, step)
    return records


def reused(folder: Path, step: str) -> dict | None:
    """The record of the stage finished in `folder`, or None."""
    marker = folder / "stage.json"
    if not marker.is_file():
        return None
    rec = json.loads(marker.read_text())
    rec["status"] = "reused"
    say(f"{step}: reused ({folder.name}, {rec['wall_s']:.0f} s when it ran)")
    return rec


def run_stage(st: Stage, keys: dict, folder: Path, ctx: Context, step: str) -> dict:
    """Compute the stage in `folder`: settings.json first (what the key
    stands for), stage.json last (the record: times, device, what the
    stage's function returned)."""
    say(f"{step}: running in {folder}")
    folder.mkdir(parents=True, exist_ok=True)
    inputs = {d: keys[d] for d in st.deps}
    atomic_write_text(
        folder / "settings.json",
        json.dumps(
            {"stage": st.name, "key": keys[st.name], "settings": st.settings, "inputs": inputs}, indent=1, default=str
        ),
    )
    t0, c0 = time.perf_counter(), cpu_seconds()
    info = st.run(ctx, folder) or {}
    rec = {
        "stage": st.name,
        "key": keys[st.name],
        "folder": folder.name,
        "deps": list(st.deps),
        "wall_s": time.perf_counter() - t0,
        "cpu_s": cpu_seconds() - c0,
        "finished": time.time(),
        "device": ctx.device or default_device(),
        "info": info,
    }
    atomic_write_text(folder / "stage.json", json.dumps(rec, indent=1, default=str))
    rec["status"] = "ran"
    say(f"{step}: done in {rec['wall_s']:.0f} s (CPU {rec['cpu_s']:.0f} s)")
    return rec
