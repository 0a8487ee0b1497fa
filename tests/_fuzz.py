"""Seeded mutations of valid files, and the judgement of what a reader made of
them (tests/test_fuzz_files.py; the file kinds are in tests/_fuzz_kinds.py).

Every mutated file is read by rote's reader and by the kind's reference, a
strict parser written for the test that says what the file means: `Invalid`
(the file breaks its format), `Valid(value)` (the value a correct reader
returns) or `Maybe(value)` (the reference cannot tell, e.g. a YAML config's
schema: refusing is fine, accepting must give `value`). The outcome:

* ``refused``: a documented error -- ValueError (or a subclass) or
  FileNotFoundError whose message names the mutated file;
* ``accepted``: the reader returned what the reference says;
* failures: ``undocumented`` (another exception, or one not naming the
  file), ``silently accepted`` (the reference says Invalid), ``wrong
  value``, ``valid refused`` (the reference says Valid: a reader stricter
  than its format), ``hang`` (no answer within the time limit).

A crash of the interpreter (a segfault, an abort) ends the test run itself;
faulthandler, on under pytest, prints where.
"""

from __future__ import annotations

import signal
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

FAILURES = ("undocumented", "silently accepted", "wrong value", "valid refused", "hang")


class Invalid(Exception):
    """The reference's verdict: the file breaks its format."""


@dataclass
class Valid:
    value: Any


@dataclass
class Maybe:
    value: Any


class Hang(Exception):
    pass


@dataclass
class Kind:
    """A kind of file rote reads. `setup(folder)` writes valid files and returns
    a context dict whose "path" is the file to mutate; `read(ctx)` runs
    rote's reader; `reference(ctx, data)` judges the mutated bytes;
    `same(result, value)` compares the reader's result with the reference's
    value; `mutators`: the kind's own mutations, (data, rng, ctx) -> bytes."""

    name: str
    setup: Callable[[Path], dict]
    read: Callable[[dict], Any]
    reference: Callable[[dict, bytes], Any]
    same: Callable[[Any, Any], bool]
    text: bool = False
    mutators: list = field(default_factory=list)
    cost: int = 1  # relative time per file: a profile tries count // cost files of the kind


# --------------------------------------------------------------------------- generic mutations


def _at(rng, data: bytes) -> int:
    return int(rng.integers(0, len(data))) if data else 0


def truncate(data, rng, ctx):
    return data[: _at(rng, data)]


def flip_bits(data, rng, ctx):
    b = bytearray(data)
    for _ in range(int(rng.integers(1, 4))):
        if b:
            b[_at(rng, b)] ^= 1 << int(rng.integers(0, 8))
    return bytes(b)


def set_bytes(data, rng, ctx):
    b = bytearray(data)
    for _ in range(int(rng.integers(1, 4))):
        if b:
            b[_at(rng, b)] = int(rng.integers(0, 256))
    return bytes(b)


def insert_bytes(data, rng, ctx):
    k = _at(rng, data)
    return data[:k] + rng.integers(0, 256, int(rng.integers(1, 9))).astype(np.uint8).tobytes() + data[k:]


def delete_bytes(data, rng, ctx):
    k = _at(rng, data)
    return data[:k] + data[k + int(rng.integers(1, 17)) :]


def duplicate_bytes(data, rng, ctx):
    k = _at(rng, data)
    return data[:k] + data[k : k + int(rng.integers(1, 65))] + data[k:]


def append_bytes(data, rng, ctx):
    return data + rng.integers(0, 256, int(rng.integers(1, 33))).astype(np.uint8).tobytes()


def empty(data, rng, ctx):
    return b""


BYTE_MUTATORS = [truncate, flip_bits, set_bytes, insert_bytes, delete_bytes, duplicate_bytes, append_bytes, empty]

# --------------------------------------------------------------------------- text mutations

BAD_TOKENS = [
    "nan",
    "-nan",
    "NaN",
    "inf",
    "-inf",
    "Infinity",
    "1e999",
    "-1e999",
    "1e-999",
    "x",
    "1.2.3",
    "0x1F",
    "--1",
    "1,5",
    "\u00e9",
    "9" * 40,
    "-0",
]


def _lines(data: bytes):
    return data.decode("utf-8").split("\n")


def _joined(lines) -> bytes:
    return "\n".join(lines).encode("utf-8")


def drop_line(data, rng, ctx):
    lines = _lines(data)
    del lines[_at(rng, lines)]
    return _joined(lines)


def duplicate_line(data, rng, ctx):
    lines = _lines(data)
    k = _at(rng, lines)
    return _joined(lines[: k + 1] + [lines[k]] + lines[k + 1 :])


def swap_lines(data, rng, ctx):
    lines = _lines(data)
    i, j = _at(rng, lines), _at(rng, lines)
    lines[i], lines[j] = lines[j], lines[i]
    return _joined(lines)


def join_lines(data, rng, ctx):
    text = data.decode("utf-8")
    breaks = [i for i, c in enumerate(text) if c == "\n"]
    if not breaks:
        return data
    k = breaks[int(rng.integers(0, len(breaks)))]
    return (text[:k] + " " + text[k + 1 :]).encode("utf-8")


def _tokens(text: str):
    """(start, end) of every maximal run of non-space characters."""
    spans, start = [], None
    for i, c in enumerate(text + " "):
        if c.isspace():
            if start is not None:
                spans.append((start, i))
                start = None
        elif start is None:
            start = i
    return spans


def _edit_token(data, rng, edit):
    text = data.decode("utf-8")
    spans = _tokens(text)
    if not spans:
        return data
    a, b = spans[int(rng.integers(0, len(spans)))]
    return (text[:a] + edit(text[a:b]) + text[b:]).encode("utf-8")


def bad_token(data, rng, ctx):
    return _edit_token(data, rng, lambda t: BAD_TOKENS[int(rng.integers(0, len(BAD_TOKENS)))])


def drop_token(data, rng, ctx):
    return _edit_token(data, rng, lambda t: "")


def duplicate_token(data, rng, ctx):
    return _edit_token(data, rng, lambda t: t + " " + t)


def scale_number(data, rng, ctx):
    """A number times 10^k or negated: plausible text, maybe an implausible value."""

    def edit(t):
        try:
            v = float(t)
        except ValueError:
            return t
        return repr(-v if rng.random() < 0.3 else v * 10.0 ** int(rng.choice([-6, -3, -1, 1, 2, 3, 6])))

    return _edit_token(data, rng, edit)


TEXT_MUTATORS = [
    drop_line,
    duplicate_line,
    swap_lines,
    join_lines,
    bad_token,
    drop_token,
    duplicate_token,
    scale_number,
]


# --------------------------------------------------------------------------- the judge


def _with_time_limit(seconds: float, fn, *args):
    def alarm(signum, frame):
        raise Hang(f"no answer within {seconds} s")

    old = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        return fn(*args)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def judge(kind: Kind, ctx: dict, data: bytes, time_limit: float = 20.0) -> tuple[str, str]:
    """(outcome, detail) of rote's reader on the mutated bytes `data`, written to ctx["path"]."""
    path = Path(ctx["path"])
    path.write_bytes(data)
    try:
        verdict = kind.reference(ctx, data)
    except Invalid as exc:
        verdict = exc
    try:
        result = _with_time_limit(time_limit, kind.read, ctx)
    except Hang as exc:
        return "hang", str(exc)
    except (ValueError, FileNotFoundError) as exc:
        if str(path) not in str(exc):
            return "undocumented", f"{type(exc).__name__} not naming the file: {exc}"
        if isinstance(verdict, Valid):
            return "valid refused", f"{exc} (the reference accepts it)"
        return "refused", ""
    except Exception as exc:  # noqa: BLE001 - any other exception is what the test looks for
        return "undocumented", f"{type(exc).__name__}: {exc}"
    if isinstance(verdict, Invalid):
        return "silently accepted", f"the reference refuses it: {verdict}"
    if not kind.same(result, verdict.value):
        return "wrong value", "the reader's result differs from the reference's"
    return "accepted", ""


def mutators_of(kind: Kind) -> list:
    return list(kind.mutators) + BYTE_MUTATORS + (TEXT_MUTATORS if kind.text else [])


def fuzz(kind: Kind, folder: Path, count: int, seed: int = 0) -> tuple[Counter, list]:
    """Run `count` seeded mutations of `kind` (round-robin over its mutators);
    returns the outcome counts and the failures as (index, mutator, outcome, detail)."""
    ctx = kind.setup(folder)
    path = Path(ctx["path"])
    original = path.read_bytes()
    mutators = mutators_of(kind)
    counts, failures = Counter(), []
    try:
        for i in range(count):
            mutate = mutators[i % len(mutators)]
            data = mutate(original, np.random.default_rng([seed, i]), ctx)
            outcome, detail = judge(kind, ctx, data)
            counts[outcome] += 1
            if outcome in FAILURES:
                failures.append((i, mutate.__name__, outcome, detail[:300]))
    finally:
        path.write_bytes(original)
    return counts, failures
