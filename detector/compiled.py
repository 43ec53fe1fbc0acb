"""The project's numba settings: :func:`jit` compiles a numeric kernel once and keeps it.

Kernels are compiled without ``fastmath`` (no reassociation, no fused multiply-adds), so
they round as the numpy code they replace (``docs/dev/compiled-kernels.md``), and with
numpy's error model (a division by zero gives inf or nan, as in numpy, instead of raising).
The machine code is cached on disk where numba finds a writable place (``__pycache__``
beside the source, else the user's cache folder, or ``NUMBA_CACHE_DIR``); where it finds
none (a read-only install and no writable home) the kernel is compiled in every process
instead of failing the import.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numba

OPTIONS: dict[str, Any] = {"nogil": True, "error_model": "numpy"}
"""Options every kernel is compiled with (``numba.njit`` keywords)."""


def jit(function: Callable | None = None, **options: Any) -> Any:
    """``numba.njit`` with :data:`OPTIONS`, cached on disk where possible; usable bare
    (``@jit``) or with more options (``@jit(inline="always")``)."""

    def compile_(fn: Callable) -> Any:
        settings = {**OPTIONS, **options}
        try:
            return numba.njit(cache=True, **settings)(fn)
        except RuntimeError:  # "cannot cache function ...: no locator available"
            return numba.njit(cache=False, **settings)(fn)

    return compile_ if function is None else compile_(function)
