"""Progress reporting for long runs (anything over a few seconds shows it).

A progress callback is any ``Callable[[int, int, str], None]`` called as ``progress(done, total,
label)``; library functions take one as an optional argument and never print on their own.
:class:`ProgressBar` is the command line's: one line on stderr, redrawn every second while a
phase runs (so that a phase which reports nothing for a while still shows its name and elapsed
time), with an ETA only where the steps are alike. :func:`end_line` ends an unfinished bar's
line, so that whatever is printed next (a message, the command line's error) starts a line of its own.
"""

from __future__ import annotations

import sys
import threading
import time
import weakref
from collections.abc import Callable
from typing import TextIO

Progress = Callable[[int, int, str], None]

_lock = threading.Lock()
_open: ProgressBar | None = None  # the bar whose line is drawn and not yet ended
_live: weakref.WeakSet[ProgressBar] = weakref.WeakSet()  # bars whose heartbeat may still redraw


def end_line() -> None:
    """End the line of the bar drawn last, if it is unfinished, and stop every bar's heartbeat
    until that bar is called again (so nothing is redrawn after the command's own output)."""
    global _open
    with _lock:
        for bar in _live:
            bar.paused = True
        if _open is not None:
            _open.stream.write("\n")
            _open.stream.flush()
            _open = None


class ProgressBar:
    """A one-line progress bar on `stream` (default stderr), usable as a :data:`Progress`.

    With `delay` > 0 nothing is drawn until that many seconds have passed, so that runs which
    turn out short stay quiet. `eta` estimates the remaining time as the mean time per step
    times the steps left: pass False where steps differ in cost (phases of a command), where it
    would mislead. Every `heartbeat` seconds (None: never) the bar is redrawn with the current
    elapsed time while its line is open.
    """

    def __init__(self, stream: TextIO | None = None, width: int = 30, delay: float = 0.0, eta: bool = True,
                 heartbeat: float | None = 1.0) -> None:
        self.started = time.perf_counter()
        self.stream = sys.stderr if stream is None else stream
        self.width = width
        self.delay = delay
        self.eta = eta
        self.heartbeat = heartbeat
        self.drawn = False
        self.state: tuple[int, int, str] | None = None
        self.paused = False
        self._ticker: threading.Thread | None = None

    def __call__(self, done: int, total: int, label: str) -> None:
        with _lock:
            self.state = (done, total, label)
            self.paused = False
            _live.add(self)
            self._draw()
        if self.heartbeat and self._ticker is None and done < total:
            self._ticker = threading.Thread(target=self._tick, name="progress-heartbeat", daemon=True)
            self._ticker.start()

    def _draw(self) -> None:
        """Draw the current state (the caller holds the lock)."""
        global _open
        assert self.state is not None
        done, total, label = self.state
        elapsed = time.perf_counter() - self.started
        if not self.drawn and elapsed < self.delay:
            return
        if _open is not None and _open is not self:  # another bar's unfinished line (a nested phase)
            _open.stream.write("\n")
            _open = None
        self.drawn = True
        remaining = ""
        if self.eta and 0 < done < total:
            remaining = f", eta {elapsed / done * (total - done):4.0f}s"
        bar = "#" * int(self.width * done / max(total, 1))
        line = f"\r[{bar:<{self.width}}] {done}/{total} {label:<24} {elapsed:5.0f}s{remaining}"
        clear = "\x1b[K" if getattr(self.stream, "isatty", lambda: False)() else ""  # a shorter redraw leaves no tail
        self.stream.write(line + clear)
        if done >= total:
            self.stream.write("\n")
            _open = None
        else:
            _open = self
        self.stream.flush()

    def _tick(self) -> None:
        """Redraw every `heartbeat` seconds while this bar's line is open or not yet drawn."""
        while True:
            time.sleep(self.heartbeat)  # type: ignore[arg-type]
            with _lock:
                assert self.state is not None
                finished = self.state[0] >= self.state[1]
                if finished or self.paused or (self.drawn and _open is not self):
                    self._ticker = None
                    return
                self._draw()
