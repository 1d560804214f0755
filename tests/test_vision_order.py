"""vision/order.py gives the numbers numpy's median and percentile give (detection's results rest on them)."""
import numpy as np
import pytest

from clp_klipper.vision import order


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_median_and_percentile_are_numpys(dtype):
    rng = np.random.default_rng(7)
    for k in range(3000):
        n = int(rng.integers(1, 60)) if k % 3 else int(rng.integers(60, 9000))
        kind = k % 4
        if kind == 0:
            a = rng.normal(0, 10, n)
        elif kind == 1:
            a = rng.integers(0, 6, n) / 8.0                       # many ties
        elif kind == 2:
            a = np.sqrt(rng.integers(0, 2_000_000, n)) / 8.0      # the gradient magnitudes detection sorts
        else:
            a = rng.uniform(-1e-3, 1e6, n)
        a = a.astype(dtype)
        for q in (25, 50, 75, 90, 0, 100):
            want, got = np.percentile(a, q), order.percentile(a.copy(), q)
            assert got.dtype == want.dtype and (got == want or (np.isnan(got) and np.isnan(want))), (n, q)
        want, got = np.median(a), order.median(a.copy())
        assert got.dtype == want.dtype and got == want, n
        assert np.signbit(got) == np.signbit(want) or got != 0
