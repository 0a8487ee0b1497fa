"""Deprecated alias of :mod:`rote.utils.checks`, kept for one release."""

from rote.utils.deprecation import alias_module

alias_module(__name__, "rote.utils.checks")
