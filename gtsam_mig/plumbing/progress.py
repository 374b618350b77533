"""Progress reporting for long runs (anything over a few seconds shows it).

A progress callback is any ``Callable[[int, int, str], None]`` called as ``progress(done, total,
label)``; library functions take one as an optional argument and never print on their own.
:class:`ProgressBar` is the command line's: one line with an ETA on stderr.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import TextIO

Progress = Callable[[int, int, str], None]


class ProgressBar:
    """A one-line progress bar with an ETA on `stream` (default stderr), usable as a :data:`Progress`.

    With `delay` > 0 nothing is drawn until that many seconds have passed, so that runs which
    turn out short stay quiet.
    """

    def __init__(self, stream: TextIO | None = None, width: int = 30, delay: float = 0.0) -> None:
        self.started = time.perf_counter()
        self.stream = sys.stderr if stream is None else stream
        self.width = width
        self.delay = delay
        self.drawn = False

    def __call__(self, done: int, total: int, label: str) -> None:
        elapsed = time.perf_counter() - self.started
        if not self.drawn and elapsed < self.delay:
            return
        self.drawn = True
        eta = f"{elapsed / done * (total - done):4.0f}s" if done else "    ?"
        bar = "#" * int(self.width * done / max(total, 1))
        self.stream.write(f"\r[{bar:<{self.width}}] {done}/{total} {label:<24} {elapsed:5.0f}s, eta {eta}")
        if done >= total:
            self.stream.write("\n")
        self.stream.flush()
