"""Deprecated alias of :mod:`rote.eval.annotations`, kept for one release."""

from rote.utils.deprecation import alias_module

alias_module(__name__, "rote.eval.annotations")
