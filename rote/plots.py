"""Deprecated alias of :mod:`rote.apps.plots`, kept for one release."""

from rote.utils.deprecation import alias_module

alias_module(__name__, "rote.apps.plots")
