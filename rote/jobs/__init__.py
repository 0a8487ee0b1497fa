"""Deprecated: moved to rote.method.ppscore_job; kept for one release."""

from rote.utils.deprecation import warn_moved

warn_moved(__name__, "rote.method.ppscore_job")

from rote.method.ppscore_job import *  # noqa: F401,F403
