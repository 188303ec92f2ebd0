"""One BLAS thread for the add-on's numpy work, whatever the host process set.

The networks' calls are one-row products and the field build's are (P, 3) x (3, 64): too small for
BLAS threads to help. Inside Blender (whose Python we do not start, so OPENBLAS_NUM_THREADS cannot
be set before numpy loads) OpenBLAS still starts one thread per core, and its idle threads spin:
on 2 cores a 16 s rollout took 1.4x the wall time and 2.8x the CPU time of one thread, the
100k-triangle chair's field 2.3x the CPU time. `one_blas_thread` limits BLAS to one thread for the
duration of a call (threadpoolctl, bundled with the extension) and restores the host's setting
after it, so Blender's other numpy users keep theirs. Without threadpoolctl it does nothing.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from typing import ParamSpec, TypeVar

try:
    from threadpoolctl import threadpool_limits
except ImportError:  # pragma: no cover - the extension bundles it; a bare checkout may lack it
    threadpool_limits = None

_P = ParamSpec("_P")
_R = TypeVar("_R")


def blas_limit() -> AbstractContextManager[object]:
    """A context in which BLAS runs one thread (the host's setting is restored on exit)."""
    if threadpool_limits is None:
        return nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


def one_blas_thread(fn: Callable[_P, _R]) -> Callable[_P, _R]:
    """Decorator: `fn` runs under `blas_limit`."""

    @functools.wraps(fn)
    def wrapped(*args: _P.args, **kwargs: _P.kwargs) -> _R:
        with blas_limit():
            return fn(*args, **kwargs)

    return wrapped
