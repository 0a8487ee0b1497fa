"""Deprecated: moved to rote.method.fbs and rote.models.losses; kept for one release."""

from rote.utils.deprecation import warn_moved

warn_moved(__name__, "rote.method.fbs and rote.models.losses")

from rote.method.fbs import *  # noqa: F401,F403
from rote.models.losses import *  # noqa: F401,F403
