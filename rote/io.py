"""Deprecated alias of :mod:`rote.data.detections`, kept for one release."""

from rote.utils.deprecation import alias_module

alias_module(__name__, "rote.data.detections")
