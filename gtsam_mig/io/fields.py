"""Fields of text files: one parser for the numbers every reader takes, with file and line."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gtsam_mig.plumbing.errors import FileFormatError


def finite_number(text: str, what: str, path: str | Path, line: int) -> float:
    """`text` as a finite float, or a FileFormatError naming `what`, the file and the line."""
    try:
        value = float(text)
    except ValueError:
        raise FileFormatError(f"{what} is not a number: {text!r}", path, line) from None
    if not np.isfinite(value):
        raise FileFormatError(f"{what} is not finite: {text!r}", path, line)
    return value
