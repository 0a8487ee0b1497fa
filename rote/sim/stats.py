"""Deprecated alias of :mod:`rote.sim.counts`, kept for one release."""

from rote.utils.deprecation import alias_module

alias_module(__name__, "rote.sim.counts")
