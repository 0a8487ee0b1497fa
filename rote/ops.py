"""Deprecated alias of :mod:`rote.geometry.ops`, kept for one release."""

from rote.utils.deprecation import alias_module

alias_module(__name__, "rote.geometry.ops")
