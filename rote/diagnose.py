"""Deprecated alias of :mod:`rote.apps.diagnose`, kept for one release."""

from rote.utils.deprecation import alias_module

alias_module(__name__, "rote.apps.diagnose")
