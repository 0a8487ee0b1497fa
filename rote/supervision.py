"""Deprecated: moved to rote.method.fbs and rote.models.losses; kept for one release."""

from rote.utils.deprecation import warn_moved

warn_moved(__name__, "rote.method.fbs and rote.models.losses")

from rote.method.fbs import *  # noqa: F401,F403
from rote.method.fbs import AUTHORS_ONES_WEIGHT as REFERENCE_ONES_WEIGHT  # noqa: E402,F401  (old names)
from rote.method.fbs import FBS_PRESETS as PRESETS  # noqa: E402,F401
from rote.models.losses import *  # noqa: F401,F403
