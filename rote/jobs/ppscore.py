"""Deprecated alias of :mod:`rote.method.ppscore_job`, kept for one release."""

from rote.utils.deprecation import alias_module

alias_module(__name__, "rote.method.ppscore_job")
