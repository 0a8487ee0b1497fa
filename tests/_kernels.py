"""Every test of a module that imports `band_count_kernel` runs once per build
of the radius-count loop this machine can run (rote._core.set_band_count_kernel):
the baseline one and, on an AVX2 CPU, the AVX2 one."""

import pytest

from rote import _core

KERNELS = ("baseline", "avx2")


@pytest.fixture(autouse=True, params=KERNELS)
def band_count_kernel(request):
    before = _core.band_count_kernel()
    try:
        _core.set_band_count_kernel(request.param)
    except ValueError as exc:  # no AVX2 on this CPU or in this build
        pytest.skip(str(exc))
    yield request.param
    _core.set_band_count_kernel(before)
