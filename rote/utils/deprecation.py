"""Old import paths, kept for one release after the package took its layers
(``rote.boxes`` is now ``rote.geometry.boxes``, ...): each old module is a
two-line file that makes itself an alias of the new one."""

from __future__ import annotations

import importlib
import sys
import warnings

__all__ = ["alias_module", "renamed_value", "warn_moved", "warn_renamed_attribute"]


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


def renamed_value(value, renames: dict, option: str):
    """`value`, or its new name where it is an old one (``"reference"`` of four
    options before they got names of their own), with a DeprecationWarning."""
    if isinstance(value, str) and value in renames:
        warnings.warn(
            f"{option} {value!r} is deprecated and will be removed in the next release: it is now {renames[value]!r}",
            DeprecationWarning,
            stacklevel=3,
        )
        return renames[value]
    return value


def warn_renamed_attribute(module: str, old: str, new: str) -> None:
    """The DeprecationWarning of a module attribute read by its old name (a module's ``__getattr__``)."""
    warnings.warn(
        f"{module}.{old} is deprecated and will be removed in the next release: use {module}.{new}",
        DeprecationWarning,
        stacklevel=3,
    )
