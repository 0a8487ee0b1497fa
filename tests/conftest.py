"""Shared pytest configuration of rote's tests."""

# ---------------------------------------------------------------- hypothesis
# Profiles of the property-based tests (tests/test_properties_*.py, issue #20).
# "short" (the default, CI): reproducible (derandomize), no deadline (the
# core's first call builds thread pools). "long": ROTE_HYPOTHESIS=long, 100x
# the examples of every test, fresh random inputs each run (print_blob tells
# how to replay a failure). Tests scale their own counts from the profile's
# max_examples (see `examples()` in the test modules); ROTE_HYPOTHESIS_EXAMPLES=N
# replaces that base count (100 short, 10,000 long), e.g. to run the long
# profile in chunks with --hypothesis-seed.
import os as _os

try:
    from hypothesis import HealthCheck as _HealthCheck
    from hypothesis import settings as _settings
except ImportError:  # the test extra is not installed: the property tests skip themselves
    pass
else:
    _common = dict(
        deadline=None,
        database=None,
        print_blob=True,
        suppress_health_check=[_HealthCheck.too_slow, _HealthCheck.data_too_large],
    )
    _settings.register_profile("short", max_examples=100, derandomize=True, **_common)
    _settings.register_profile("long", max_examples=100 * 100, derandomize=False, **_common)
    _profile = _os.environ.get("ROTE_HYPOTHESIS", "short")
    if _profile not in ("short", "long"):
        raise ValueError(f"ROTE_HYPOTHESIS must be 'short' or 'long', got {_profile!r}")
    _settings.load_profile(_profile)
    if _os.environ.get("ROTE_HYPOTHESIS_EXAMPLES"):
        _settings.register_profile(
            _profile + "-n", _settings.get_profile(_profile), max_examples=int(_os.environ["ROTE_HYPOTHESIS_EXAMPLES"])
        )
        _settings.load_profile(_profile + "-n")
# ------------------------------------------------------------ end hypothesis
