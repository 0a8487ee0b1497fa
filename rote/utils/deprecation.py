"""Old import paths, kept for one release after the package took its layers
(``rote.boxes`` is now ``rote.geometry.boxes``, ...): each old module is a
two-line file that makes itself an alias of the new one."""

from __future__ import annotations

import importlib
import sys
import warnings

__all__ = ["alias_module", "warn_moved"]


def warn_moved(old: str, new: str) -> None:
    warnings.warn(
        f"{old} is deprecated and will be removed in the next release: import {new} instead",
        DeprecationWarning,
        stacklevel=4,
    )


def alias_module(old: str, new: str) -> None:
    """Make the module named `old` the very module `new` (so that attributes set
    on one are seen through the other), with a DeprecationWarning."""
    warn_moved(old, new)
    sys.modules[old] = importlib.import_module(new)
