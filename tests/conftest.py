"""Shared pytest configuration of rote's tests: the hypothesis profiles and the
simulated worlds that test modules share."""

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

import pytest as _pytest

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


# ------------------------------------------------------------------ worlds
# Simulated worlds shared by the test modules, each built once per session.
# They are read-only: a test that writes into its dataset works on its own
# copy (`linked_copy` in _import_layouts.py links the files of a shared world
# into a new folder, where new files and folders stay local). Each fixture
# checks at the end of the session that no file of its world changed.
def _listing(root):
    """{relative path: (size, mtime)} of every file under root, through links."""
    files = {}
    for folder, _, names in _os.walk(root, followlinks=True):
        for name in names:
            path = _os.path.join(folder, name)
            st = _os.stat(path)
            files[_os.path.relpath(path, root)] = (st.st_size, st.st_mtime_ns)
    return files


def _read_only(root):
    """Yields root; fails the session if a test added, removed or changed a file under it."""
    before = _listing(root)
    yield root
    after = _listing(root)
    changed = sorted(set(before) ^ set(after) | {f for f in before.keys() & after.keys() if before[f] != after[f]})
    assert not changed, f"a test wrote into the shared world {root}: {changed[:5]}"


@_pytest.fixture(scope="session")
def kitti_world(tmp_path_factory):
    """The training tests' source world: kitti-like, seed 0, two traversals of
    100 m (22 train, 8 val scans), 500 firings per turn, no PP-scores."""
    from _import_layouts import kitti_world as simulated

    root = simulated(tmp_path_factory.mktemp("kitti_world") / "kitti")
    yield from _read_only(root)


@_pytest.fixture(scope="session")
def lyft_world():
    """The importer tests' world (_import_layouts.world(): lyft-like, seed 1,
    three traversals of 120 m, 200 firings per turn), made once per session
    for the tests that call world() and those that take this fixture. Not
    checked for writes: world_ppscores() adds its ppscore_map/ later."""
    from _import_layouts import world

    return world()


@_pytest.fixture(scope="session")
def lyft_scored(lyft_world, tmp_path_factory):
    """lyft_world linked into a folder of its own, with map-mode PP-scores in ppscore/."""
    from _import_layouts import linked_copy

    from rote.method.ppscore_job import run_ppscore_job

    root = linked_copy(lyft_world, tmp_path_factory.mktemp("lyft_scored") / "lyft")
    run_ppscore_job(root, mode="map", progress=False, report=False)
    yield from _read_only(root)
