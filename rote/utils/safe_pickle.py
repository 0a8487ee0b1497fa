"""Reading pickles and checkpoints from elsewhere without running their code.

A pickle names the functions that rebuild its objects, and a plain
``pickle.load`` calls whatever it names (``os.system`` included). rote reads
OpenPCDet ``result.pkl`` / info files, its own ground-truth databases and
outside lists (track lists, idx-info) through :func:`load_pickle` /
:func:`loads` instead, which admit only

* plain containers and scalars: list, tuple, dict, set, frozenset, str,
  bytes, bytearray, int, float, bool, None, complex;
* numpy arrays, numpy scalars and plain (non-structured) dtypes, by the
  globals numpy 1.x and 2.x pickles use (:data:`ADMITTED`);

and refuse anything else with an :class:`UnsafePickleError` (a ValueError)
naming the file and the refused global (``posix.system``, say).

Numpy's rebuilders are admitted through checks, not as they are: the
``ndarray`` type only as ``_reconstruct``'s first argument (called directly
it can build an object array over raw bytes), dtypes only without fields or
sub-arrays and with the layout of their type string, each dtype's and each
array's state set once, before any use. Structured arrays are therefore
refused. The pure-Python unpickler does the work (about 6x slower than
``pickle.load``: about a second for a KITTI val ``result.pkl``).

Checkpoints load through :func:`load_checkpoint_file`: ``torch.load`` with
``weights_only=True`` (tensors, containers and scalars only); a file that
needs more is refused with a message that names it and the trust flag
(``--trust-checkpoint``, ``trust=True``), which loads it with
``weights_only=False`` and so may run its code. Before either, the CRC-32
of every record of the checkpoint's zip archive is checked (torch.load does
not check them), so a damaged file is refused rather than loaded with other
weights.
"""

from __future__ import annotations

import importlib
import io
import os
import pickle
import re
import zipfile

import numpy as np

__all__ = ["load_pickle", "loads", "load_checkpoint_file", "UnsafePickleError", "UnsafeCheckpointError", "ADMITTED"]


class UnsafePickleError(ValueError):
    """A pickle that asks for more than plain data: refused unread."""


class UnsafeCheckpointError(ValueError):
    """A checkpoint that ``torch.load(weights_only=True)`` refuses."""


class _Refused(Exception):
    """What the unpickler refused; :func:`loads` names the file."""


_BUILTINS = {
    t.__name__: t for t in (list, tuple, dict, set, frozenset, str, bytes, bytearray, int, float, bool, complex)
}
_NUMPY_CORE = (("multiarray", "_reconstruct"), ("multiarray", "scalar"), ("numeric", "_frombuffer"))

#: The globals a pickle may name (``module.name``); everything else is refused.
#: ``__builtin__`` is the name protocol-2 pickles give ``builtins``;
#: ``_codecs.encode`` is how they write bytes (admitted for latin-1 only).
ADMITTED = tuple(
    [f"{m}.{n}" for m in ("builtins", "__builtin__") for n in _BUILTINS]
    + ["_codecs.encode", "numpy.dtype", "numpy.ndarray"]
    + [f"numpy.{core}.{sub}.{n}" for core in ("core", "_core") for sub, n in _NUMPY_CORE]
)


def _numpy_function(sub: str, name: str):
    """numpy's own `name` (numpy 2 keeps it in numpy._core, numpy 1 in numpy.core)."""
    for core in ("numpy._core", "numpy.core"):
        try:
            return getattr(importlib.import_module(f"{core}.{sub}"), name)
        except (ImportError, AttributeError):
            continue
    raise ImportError(f"numpy has no {sub}.{name}")  # pragma: no cover - every numpy >= 1.23 has them


_reconstruct = _numpy_function("multiarray", "_reconstruct")
_scalar = _numpy_function("multiarray", "scalar")
_frombuffer = _numpy_function("numeric", "_frombuffer")


class _NDArrayType:
    """Stands for ``numpy.ndarray`` in a pickle: accepted by ``_reconstruct``, nothing else."""

    def __repr__(self):
        return "<numpy.ndarray, as a pickle names it>"

    def __call__(self, *args, **kwargs):
        raise _Refused("a call of numpy.ndarray (admitted only as the type numpy's _reconstruct rebuilds)")


_NDARRAY = _NDArrayType()


def _latin1(text, encoding="latin1"):
    """``_codecs.encode`` as protocol-2 pickles use it (bytes written as latin-1 text)."""
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        raise _Refused(f"_codecs.encode with {encoding!r} (admitted for latin-1 text only)")
    return text.encode("latin-1")


class _SafeUnpickler(pickle._Unpickler):
    """pickle's pure-Python unpickler with an allowlist (find_class) and a
    BUILD that sets only the state of numpy arrays and dtypes it made."""

    dispatch = dict(pickle._Unpickler.dispatch)

    def __init__(self, file):
        super().__init__(file)
        self._unbuilt = {}  # id -> the array or dtype made here whose state is not yet set

    def find_class(self, module, name):
        key = f"{module}.{name}"
        if key not in ADMITTED:
            raise _Refused(f"the pickle global {key}")
        if module in ("builtins", "__builtin__"):
            return _BUILTINS[name]
        return {
            "encode": _latin1,
            "dtype": self._dtype,
            "ndarray": _NDARRAY,
            "_reconstruct": self._reconstruct,
            "scalar": self._scalar,
            "_frombuffer": self._frombuffer,
        }[name]

    # ----------------------------------------------------------- numpy, checked

    def _plain_dtype(self, d):
        """`d`, refused unless it has no fields or sub-array and its type string's layout."""
        if not isinstance(d, np.dtype):
            raise _Refused(f"a {type(d).__name__} where numpy expects a dtype")
        if d.fields is not None or d.subdtype is not None:
            raise _Refused(f"the structured numpy dtype {d}")
        try:
            canon = np.dtype(d.str)
        except Exception:
            canon = None
        if canon is None or (d, d.itemsize, d.alignment, d.flags) != (
            canon,
            canon.itemsize,
            canon.alignment,
            canon.flags,
        ):
            raise _Refused(f"a numpy dtype whose layout does not match its type {d.str!r}")
        return d

    def _ready_dtype(self, d):
        """`d`, a dtype whose state has been set (a dtype is used only after its BUILD)."""
        self._plain_dtype(d)
        if id(d) in self._unbuilt:
            raise _Refused("a numpy dtype used before its state was set")
        return d

    def _dtype(self, obj, align=False, copy=True):
        # Always a new dtype object: BUILD must never change a dtype numpy shares.
        d = self._plain_dtype(np.dtype(obj, bool(align), True))
        self._unbuilt[id(d)] = d
        return d

    def _reconstruct(self, subtype, shape, typecode):
        if subtype is not _NDARRAY:
            raise _Refused("numpy's _reconstruct of anything but a plain ndarray")
        if not isinstance(typecode, (bytes, str)):
            raise _Refused("numpy's _reconstruct with a type that is not a type code")
        self._plain_dtype(np.dtype(typecode))
        arr = _reconstruct(np.ndarray, shape, typecode)
        self._unbuilt[id(arr)] = arr
        return arr

    def _scalar(self, dtype, *args):
        return _scalar(self._ready_dtype(dtype), *args)

    def _frombuffer(self, buf, dtype, *args):
        if not isinstance(buf, (bytes, bytearray)):
            raise _Refused(f"numpy's _frombuffer over a {type(buf).__name__}")
        return _frombuffer(buf, self._ready_dtype(dtype), *args)

    def load_build(self):
        state = self.stack.pop()
        inst = self.stack[-1]
        if self._unbuilt.get(id(inst)) is not inst:
            raise _Refused(
                f"a state for a {type(inst).__name__}: only a numpy array or dtype the pickle "
                "has just made gets one, once"
            )
        if isinstance(inst, np.ndarray):
            for part in state if isinstance(state, tuple) else (state,):
                if isinstance(part, np.dtype):
                    self._ready_dtype(part)
            inst.__setstate__(state)
            _check_characters(inst)
        else:
            inst.__setstate__(state)  # a new dtype nothing uses yet, checked before anything can
            self._plain_dtype(inst)
        del self._unbuilt[id(inst)]

    dispatch[pickle.BUILD[0]] = load_build


def _check_characters(arr: np.ndarray) -> None:
    """A str array's code points are characters (a damaged file can hold
    others, on which every string operation fails with a SystemError)."""
    if arr.dtype.kind == "U" and arr.size:
        order = arr.dtype.byteorder if arr.dtype.byteorder in "<>" else "="
        codes = np.ascontiguousarray(arr).view(f"{order}u4")
        if codes.max() > 0x10FFFF:
            raise ValueError(f"a str array holds the code point {int(codes.max()):#x}, which is no character")


def _load(f, source: str):
    unpickler = _SafeUnpickler(f)
    try:
        return unpickler.load()
    except _Refused as exc:
        raise UnsafePickleError(
            f"{source}: refused {exc} (rote reads only plain containers, numbers, strings "
            "and numpy arrays from a pickle; anything else could run code)"
        ) from None
    except Exception as exc:
        raise ValueError(f"{source}: not a readable pickle ({type(exc).__name__}: {exc})") from None
    finally:
        # The memo holds the unpickler's own methods (the numpy globals it
        # admitted), a reference cycle that would keep everything the pickle
        # built on the way alive until a full garbage collection.
        unpickler.memo.clear()


def load_pickle(path):
    """The object in the pickle file `path`, if it holds plain data only
    (see the module docstring); else an :class:`UnsafePickleError` naming
    the file and what was refused. An unreadable pickle is a ValueError
    (``{path}: not a readable pickle (...)``), a missing file a FileNotFoundError."""
    path = os.fspath(path)
    with open(path, "rb") as f:
        return _load(f, path)


def loads(data: bytes, source: str = "<bytes>"):
    """:func:`load_pickle` of pickled bytes; `source` names them in errors."""
    return _load(io.BytesIO(data), source)


def _check_archive(path: str) -> None:
    """Check the CRC-32 that torch.save stores for every record of its zip
    archive: torch.load does not, so a flipped byte in the weights would load
    silently. Legacy (pickle, not zip) checkpoints carry none."""
    if not zipfile.is_zipfile(path):
        return
    try:
        with zipfile.ZipFile(path) as archive:
            for info in archive.infolist():
                if info.CRC == 0 and info.file_size:
                    continue  # saved with torch's CRC-32 turned off (set_crc32_options)
                with archive.open(info) as record:
                    while record.read(1 << 20):
                        pass
    except Exception as exc:
        raise ValueError(
            f"{path}: not a readable checkpoint (a damaged archive: {type(exc).__name__}: {exc})"
        ) from None


_GLOBAL = re.compile(r"[Uu]nsupported (?:global: GLOBAL |GLOBAL |class )([\w.]+)")  # torch 2.0 to 2.13


def load_checkpoint_file(path, map_location="cpu", *, trust: bool = False):
    """``torch.load`` of the file `path` with ``weights_only=True``: tensors,
    containers and scalars only, no code run. A file that needs more is an
    :class:`UnsafeCheckpointError` naming it and what it holds; with
    `trust` it is loaded with ``weights_only=False`` (which may run code the
    file holds: only for files you trust). Other failures are a ValueError
    ``{path}: not a readable checkpoint (...)``."""
    import torch

    path = os.fspath(path)
    _check_archive(path)
    try:
        return torch.load(path, map_location=map_location, weights_only=not trust)
    except Exception as exc:
        msg = str(exc)
        if not trust and "weights only load failed" in msg.lower():
            found = _GLOBAL.search(msg)
            if found:
                what = f"holds {found.group(1)}, which loading without running code does not admit"
            else:
                detail = re.search(r"WeightsUnpickler error:\s*(.+)", msg)
                what = f"cannot be read without running code ({detail.group(1).strip() if detail else 'refused'})"
            raise UnsafeCheckpointError(
                f"{path}: refused: the checkpoint {what}; if you trust the file, load it with --trust-checkpoint "
                "(Python: trust=True), which may run code it holds"
            ) from None
        raise ValueError(f"{path}: not a readable checkpoint ({type(exc).__name__}: {exc})") from None
