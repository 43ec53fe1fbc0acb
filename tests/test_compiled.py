"""detector.compiled: kernels compile, are cached on disk, and still compile where no cache
folder can be written."""

import numba.core.caching
import numpy as np

from detector.compiled import jit


def _cube(x):
    return x * x * x


def test_a_kernel_is_compiled_with_an_on_disk_cache():
    kernel = jit(_cube)
    assert kernel(np.float64(3.0)) == 27.0
    assert kernel._cache.__class__.__name__ == "FunctionCache"  # numba's on-disk cache


def test_no_writable_cache_folder_compiles_without_a_cache(monkeypatch):
    # numba raises "cannot cache function ...: no locator available" at decoration when no
    # cache folder is writable (a read-only install without a writable home)
    monkeypatch.setattr(numba.core.caching.CacheImpl, "_locator_classes", [])
    kernel = jit(inline="always")(_cube)
    assert kernel(np.float64(2.0)) == 8.0
    assert kernel._cache.__class__.__name__ == "NullCache"


def test_numpy_error_model_divides_by_zero_like_numpy():
    kernel = jit(lambda a, b: a / b)
    assert kernel(1.0, 0.0) == np.inf
