"""Optional compiled loops (numba, the ``fast`` extra) for the batch route's hot spots.

Batch geopositioning (:mod:`gtsam_mig.estimation.batch`) spends most of its time outside the sensor
models in short per-row and per-point arithmetic -- whitening 2x2 blocks, summing 3x3 normal
equations, sweeping a quartic per ray bundle -- which numpy can only do as dozens of passes over
the rows. With numba installed (``pip install gtsam-mig[fast]``) those passes are fused into one
compiled loop each; without it the numpy forms run, with the same results (tested to rounding).

``GTSAM_MIG_NUMBA=0`` in the environment (read at every call) selects the numpy forms even when
numba is installed, to compare the two or to avoid the one-time compilation (a few seconds, then
cached next to the modules).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, TypeVar

F = TypeVar("F", bound=Callable[..., Any])

try:
    import numba
except ImportError:  # the numpy forms run instead
    numba = None


def available() -> bool:
    """True when numba is installed."""
    return numba is not None


def enabled() -> bool:
    """True when the compiled loops are used: numba is installed and ``GTSAM_MIG_NUMBA`` is not 0."""
    return numba is not None and os.environ.get("GTSAM_MIG_NUMBA", "1").strip() not in ("0", "false", "no")


@contextmanager
def setting_kept() -> Iterator[None]:
    """Leave ``GTSAM_MIG_NUMBA`` as it was (set to its value, or unset) when the block ends, for
    code that switches between the routes within it (the benchmarks that time both)."""
    setting = os.environ.get("GTSAM_MIG_NUMBA")
    try:
        yield
    finally:
        if setting is None:
            os.environ.pop("GTSAM_MIG_NUMBA", None)
        else:
            os.environ["GTSAM_MIG_NUMBA"] = setting


def jit(function: F | None = None, *, inline: bool = False, ieee_division: bool = False) -> Any:
    """Compile `function` with numba in nopython mode (cached on disk) when numba is installed.

    Without numba the plain Python function is returned: callers dispatch on :func:`enabled`
    and never run it uncompiled on large inputs. ``@jit(inline=True)`` has numba inline the
    function into its compiled callers, for small helpers in hot loops (a call from one
    compiled function to another costs tens of nanoseconds, arrays passed or not).
    ``@jit(ieee_division=True)`` divides as numpy does (x / 0 is inf or nan, numba's
    ``error_model="numpy"``) instead of raising ZeroDivisionError as Python does: for loops whose
    numpy forms divide so, it drops a test and a branch from every division.
    """
    if function is None:
        return lambda f: jit(f, inline=inline, ieee_division=ieee_division)
    if numba is None:
        return function
    return numba.njit(cache=True, nogil=True, inline="always" if inline else "never",
                      error_model="numpy" if ieee_division else "python")(function)
