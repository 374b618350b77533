"""What every command of the command line shares: argument types and output checks."""

from __future__ import annotations

import argparse
from pathlib import Path

from gtsam_mig.plumbing.errors import InputError


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def output_file(path: Path, option: str) -> Path:
    """Refuse an output path whose folder does not exist before the work starts."""
    folder = path.parent
    if not folder.is_dir():
        raise InputError(f"{option} {path}: the folder {folder} does not exist")
    if path.is_dir():
        raise InputError(f"{option} {path}: that is a folder")
    return path
