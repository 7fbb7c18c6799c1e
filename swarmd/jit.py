"""Ahead-of-use compilation of the few numeric kernels that must not run as Python.

Kernels are compiled with numba in nopython mode on first call and cached on disk (numba's
``__pycache__`` next to the module, or ``NUMBA_CACHE_DIR``: the systemd unit points it at the
service's cache directory). A cold compile takes seconds, so the daemon calls each layer's
``prepare()`` in a thread before it reports READY.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar, cast

import numba

_F = TypeVar("_F", bound=Callable[..., Any])


def jit(fn: _F) -> _F:
    """Compile ``fn`` in nopython mode on first use (cached on disk, releases the GIL)."""
    return cast(_F, numba.njit(cache=True, nogil=True)(fn))
