"""Keep freed memory in the process heap for the length of a large computation: :func:`retained_heap`.

glibc's malloc serves every request above its mmap threshold (at most 32 MB) with a fresh
``mmap`` and returns it with ``munmap`` when freed, so each large numpy temporary costs the
kernel faulting in and zeroing its pages again. A bundle adjustment of 11M observations makes
~20 GB of such temporaries per Levenberg-Marquardt iteration (the same shapes each time), and the
kernel's page zeroing was ~35% of its CPU time. Inside :func:`retained_heap` malloc takes large
blocks from its heap instead (``M_MMAP_MAX`` = 0) and keeps what is freed there (``M_TRIM_THRESHOLD``
= -1: never trimmed), so the next iteration's temporaries reuse pages already mapped; on leaving, the
settings are put back to glibc's defaults and ``malloc_trim`` returns the free pages to the
system. The arithmetic is untouched: only where the arrays live changes.

Setting any of these parameters ends glibc's dynamic adjustment of its thresholds for the rest
of the process, and glibc's start-up values (mmap above 128 KiB, trim above 128 KiB) would then
map and zero every numpy temporary above 128 KiB afresh for good: a batch geopositioning of 10^5
points run after the scope took 0.87 CPU s with 225k page faults against 0.56 s and 35k before
it. So the scope leaves the thresholds where glibc's dynamic adjustment takes them in a
process that has freed large arrays (mmap threshold 32 MiB, its ceiling on 64-bit; trim threshold
twice that), and the process goes on as it did before the scope.

Not glibc (macOS, musl, Windows): a no-op.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from functools import cache

# glibc's malloc.h
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
M_MMAP_MAX = -4
#: Left on leaving (module docstring): glibc's default M_MMAP_MAX, and the thresholds of its dynamic
#: adjustment at their ceiling (DEFAULT_MMAP_THRESHOLD_MAX on 64-bit, trim = 2 x mmap).
DEFAULT_MMAP_MAX = 65536
SETTLED_MMAP_THRESHOLD = 32 * 1024 * 1024
SETTLED_TRIM_THRESHOLD = 2 * SETTLED_MMAP_THRESHOLD
#: Never trim inside the scope (mallopt(3): -1 disables trimming; any int threshold, at most 2 GB,
#: still hands the top of the heap back and re-faults it when 11M observations free more than that).
RETAIN_TRIM_THRESHOLD = -1

_lock = threading.Lock()
_depth = 0


@cache
def _glibc() -> ctypes.CDLL | None:
    """The C library if it is glibc (it has mallopt and malloc_trim), else None."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name)
        libc.gnu_get_libc_version  # only glibc has it  # noqa: B018
        libc.mallopt, libc.malloc_trim  # noqa: B018
    except (OSError, AttributeError, TypeError):
        return None
    libc.mallopt.argtypes, libc.mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    libc.malloc_trim.argtypes, libc.malloc_trim.restype = [ctypes.c_size_t], ctypes.c_int
    return libc


def available() -> bool:
    """Whether :func:`retained_heap` does anything here (glibc)."""
    return _glibc() is not None


@contextmanager
def retained_heap(enabled: bool = True) -> Iterator[None]:
    """Large allocations from the heap, and freed memory kept there, until the outermost such
    scope ends (module docstring). Re-entrant and thread-safe; a no-op without glibc or when not
    `enabled` (small computations: glibc's own threshold keeps blocks up to 32 MB in the heap, and
    leaving the scope costs a trim)."""
    global _depth
    libc = _glibc()
    if libc is None or not enabled:
        yield
        return
    with _lock:
        _depth += 1
        if _depth == 1:
            libc.mallopt(M_TRIM_THRESHOLD, RETAIN_TRIM_THRESHOLD)
            libc.mallopt(M_MMAP_MAX, 0)
    try:
        yield
    finally:
        with _lock:
            _depth -= 1
            if _depth == 0:
                libc.mallopt(M_MMAP_MAX, DEFAULT_MMAP_MAX)
                libc.mallopt(M_MMAP_THRESHOLD, SETTLED_MMAP_THRESHOLD)
                libc.mallopt(M_TRIM_THRESHOLD, SETTLED_TRIM_THRESHOLD)
                libc.malloc_trim(0)
