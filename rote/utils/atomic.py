"""Atomic file writes: a temp file in the same folder, then ``os.replace``, so
that a crash never leaves a half-written output that a later run would take
for a finished one."""

from __future__ import annotations

import io
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np

__all__ = ["atomic_open", "atomic_save_npy", "atomic_write_bytes", "atomic_write_text"]


@contextmanager
def atomic_open(path, mode: str = "wb"):
    """Open a temp file next to `path` for writing; on a clean exit it
    replaces `path` in one step (``os.replace``), on an exception it is
    removed and `path` is left as it was."""
    if mode not in ("wb", "w"):
        raise ValueError(f"atomic_open writes only ('wb' or 'w'), got mode {mode!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def atomic_write_bytes(path, data: bytes) -> Path:
    with atomic_open(path, "wb") as f:
        f.write(data)
    return Path(path)


def atomic_write_text(path, text: str) -> Path:
    # Bytes, not text mode: the same newlines on every platform.
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_save_npy(path, array) -> Path:
    buf = io.BytesIO()
    np.save(buf, np.asarray(array), allow_pickle=False)
    return atomic_write_bytes(path, buf.getvalue())
