"""Deprecated alias of :mod:`rote.sim.example_scene`, kept for one release."""

from rote.utils.deprecation import alias_module

alias_module(__name__, "rote.sim.example_scene")
