"""NaN-aware statistics (nanstats.py) against NumPy, silent on all-NaN slices, in threads."""

import warnings
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from timelapse_velocity.nanstats import nanmedian


def test_nanmedian_equals_numpy_and_is_nan_on_empty_slices_without_warning():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(6, 7, 5, 2))
    a[rng.random(a.shape) < 0.4] = np.nan
    a[2, 3] = np.nan  # all-NaN slices along axis 2
    a[4, :, :, 1] = np.nan
    for axis in (0, 1, 2, 3):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            want = np.nanmedian(a, axis=axis)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            got = nanmedian(a, axis=axis)
        np.testing.assert_array_equal(got, want)
    assert np.isnan(nanmedian(a, axis=2)[2, 3]).all()


def test_nanmedian_silent_in_threads():
    a = np.full((50, 20, 2), np.nan)
    a[::2, :3] = 1.0

    def many(_):
        return [nanmedian(a, axis=1) for _ in range(200)]

    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        with ThreadPoolExecutor(4) as pool:
            results = list(pool.map(many, range(8)))
    assert not [w for w in seen if issubclass(w.category, RuntimeWarning)]
    assert all(np.array_equal(r[0], results[0][0], equal_nan=True) for r in results)
    assert np.isnan(results[0][0][1]).all() and (results[0][0][0] == 1.0).all()
