"""Input checks shared by the public API: clear ValueErrors naming the problem."""

from __future__ import annotations

import numpy as np


def as_real_array(array, name: str) -> np.ndarray:
    """`array` as a numpy array of real numbers (integers or floats), or a
    ValueError naming `name` (ragged lists, strings, objects, complex)."""
    try:
        arr = np.asarray(array)
    except Exception as exc:  # ragged lists and the like
        raise ValueError(f"{name} could not be converted to an array: {exc}") from None
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise ValueError(f"{name} must hold real numbers, got dtype {arr.dtype}")
    return arr


def as_points(array, name: str = "points", *, allow_empty: bool = True) -> np.ndarray:
    """Return `array` as a C-contiguous float32 (N, 3+) array, or raise ValueError.

    Accepts anything numpy converts to a real-valued (N, k >= 3) array; the
    coordinates must be finite. Extra columns are kept (the core skips them).
    """
    arr = as_real_array(array, name)
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise ValueError(f"{name} must have shape (N, 3) or (N, 3+), got {arr.shape}")
    if arr.shape[0] == 0 and not allow_empty:
        raise ValueError(f"{name} is empty")
    xyz = arr[:, :3]
    if not np.isfinite(xyz).all():
        bad = int(np.flatnonzero(~np.isfinite(xyz).all(axis=1))[0])
        raise ValueError(f"{name} has non-finite coordinates (NaN or inf), first at row {bad}")
    if np.issubdtype(arr.dtype, np.floating) and arr.dtype != np.float32:
        # float64 -> float32: values beyond float32's range would become inf.
        if arr.shape[0] and np.abs(xyz).max() > np.finfo(np.float32).max:
            raise ValueError(f"{name} has coordinates beyond the float32 range")
    return np.ascontiguousarray(arr, dtype=np.float32)


def as_count(value, name: str, minimum: int = 1) -> int:
    """`value` as an int >= minimum (ints, numpy/torch integer scalars; not
    bools or floats), or a ValueError naming `name`."""
    import operator

    if isinstance(value, bool):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    try:
        v = operator.index(value)
    except TypeError:
        raise ValueError(f"{name} must be an integer, got {value!r}") from None
    if v < minimum:
        raise ValueError(f"{name} must be at least {minimum}, got {v}")
    return int(v)


def as_finite(value, name: str) -> float:
    """`value` as a finite float, or a ValueError naming `name`."""
    try:
        f = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not np.isfinite(f):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return f


def as_choice(value, allowed, name: str):
    """`value` if it is one of `allowed`, or a ValueError naming `name` and the choices."""
    if value not in allowed:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, allowed))}, got {value!r}")
    return value


def as_positive_number(value, name: str) -> float:
    """`value` (an int or float, not a bool or a string) as a positive
    finite float, or a ValueError naming `name`."""
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, float, np.integer, np.floating))
        or not 0 < float(value) < float("inf")
    ):
        raise ValueError(f"{name} must be a positive number, got {value!r}")
    return float(value)


def as_radius(radius, name: str = "radius") -> float:
    try:
        value = float(radius)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {radius!r}") from None
    if not np.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be a positive finite number, got {radius!r}")
    return value


def as_threads(num_threads) -> int:
    """0 means every core; otherwise a positive int."""
    if num_threads is None:
        return 0
    if isinstance(num_threads, bool) or not isinstance(num_threads, (int, np.integer)) or num_threads < 1:
        raise ValueError(f"num_threads must be a positive integer or None, got {num_threads!r}")
    return int(num_threads)


def as_pose(pose, name: str = "pose") -> np.ndarray:
    arr = np.asarray(pose, dtype=np.float64)
    if arr.shape != (4, 4):
        raise ValueError(f"{name} must be a 4x4 matrix, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} has non-finite values")
    return np.ascontiguousarray(arr)
