"""The timing helper every benchmark script shares (scripts import it from their own folder)."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")


def best_time(function: Callable[[], T], repeats: int = 3) -> tuple[float, T]:
    """The fastest of `repeats` wall-clock runs of `function` (seconds), and its last result."""
    times, result = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        result = function()
        times.append(time.perf_counter() - start)
    return min(times), result  # type: ignore[return-value]
