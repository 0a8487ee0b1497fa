"""Deprecated: moved to rote.utils.atomic and rote.utils.parallel; kept for one release."""

from rote.utils.deprecation import warn_moved

warn_moved(__name__, "rote.utils.atomic and rote.utils.parallel")

from rote.utils.atomic import *  # noqa: F401,F403
from rote.utils.parallel import *  # noqa: F401,F403
