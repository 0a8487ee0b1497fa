"""Deprecated alias of :mod:`rote.apps.cli`, kept for one release."""

from rote.utils.deprecation import alias_module

alias_module(__name__, "rote.apps.cli")
