"""Deprecated alias of :mod:`rote.method.authors_format`, kept for one release."""

from rote.utils.deprecation import alias_module

alias_module(__name__, "rote.method.authors_format")
