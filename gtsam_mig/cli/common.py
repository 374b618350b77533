"""What every command of the command line shares: argument types, output checks and worded warnings.

Every command checks its inputs before it starts work: numbers by the argparse types below (the
message names the flag: ``argument --threshold: must be positive, got -1``), ranges and output
paths in its ``run`` function before anything is read, matched or solved. An output path's folder
must exist and be writable; an existing file is replaced only with ``--force`` (a previous run's
output), and a file of another kind (a GeoTIFF where a CSV would go) is never overwritten.
"""

from __future__ import annotations

import argparse
import functools
import math
import os
import sys
import warnings
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import TypeVar

from gtsam_mig.plumbing.errors import InputError
from gtsam_mig.plumbing.progress import end_line

T = TypeVar("T")

#: Leading bytes of binary formats and what they are (the kinds an output never overwrites by mistake).
_MAGIC = {
    b"II*\x00": "a TIFF image", b"MM\x00*": "a TIFF image", b"II+\x00": "a BigTIFF image", b"MM\x00+": "a BigTIFF image",
    b"\x89PNG": "a PNG image", b"\xff\xd8\xff": "a JPEG image", b"\x00\x00\x00\x0cjP": "a JPEG 2000 image",
    b"NITF": "a NITF image", b"PK\x03\x04": "a zip archive (.npz)", b"PAR1": "a Parquet file", b"%PDF": "a PDF document",
    b"\xfd7zXZ": "an xz archive", b"\x1f\x8b": "a gzip archive", b"\x89HDF": "an HDF5 file", b"\x93NUMPY": "a .npy array",
}
#: The kind of content each output suffix holds; any other suffix is text (CSV, JSON, RPC text, VRT, markdown).
_SUFFIX_KINDS = {".npz": "a zip archive (.npz)", ".parquet": "a Parquet file", ".png": "a PNG image"}
TEXT = "text"
#: The robust kernels of :data:`gtsam_mig.factors.losses.DEFAULT_THRESHOLDS`, named here so that building
#: the parser imports no gtsam (a test holds the two equal).
LOSS_NAMES = ("cauchy", "geman_mcclure", "huber", "tukey", "welsch")


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def _finite(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be finite, got {text}")
    return value


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0 (sigmas, thresholds)."""
    value = _finite(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {text}")
    return value


def nonnegative_float(text: str) -> float:
    """argparse type: a finite number >= 0 (sigmas where 0 means 'none')."""
    value = _finite(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must not be negative, got {text}")
    return value


def probability(text: str) -> float:
    """argparse type: a test level strictly between 0 and 1."""
    value = _finite(text)
    if not 0 < value < 1:
        raise argparse.ArgumentTypeError(f"must be between 0 and 1 (exclusive), got {text}")
    return value


def unit_interval(text: str) -> float:
    """argparse type: a ratio in (0, 1] (Lowe's ratio)."""
    value = _finite(text)
    if not 0 < value <= 1:
        raise argparse.ArgumentTypeError(f"must be in (0, 1], got {text}")
    return value


def height_range(values: Iterable[float] | None, option: str = "--height-range") -> tuple[float, float] | None:
    """LOW HIGH with LOW < HIGH, or None."""
    if values is None:
        return None
    low, high = values
    if not (math.isfinite(low) and math.isfinite(high)):
        raise InputError(f"{option} {low:g} {high:g}: the heights must be finite")
    if low >= high:
        raise InputError(f"{option} {low:g} {high:g}: LOW must be below HIGH (reversed?)")
    return float(low), float(high)


def add_force_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--force", action="store_true",
                        help="replace the output of a previous run (a file of another kind is never overwritten)")


def file_kind(path: Path) -> str:
    """What an existing file holds: one of the binary kinds of ``_MAGIC``, :data:`TEXT` or 'binary data'."""
    with path.open("rb") as handle:
        head = handle.read(4096)
    for magic, kind in _MAGIC.items():
        if head.startswith(magic):
            return kind
    if b"\x00" in head:
        return "binary data"
    try:
        head.decode("utf-8")
    except UnicodeDecodeError as exc:
        if exc.start < len(head) - 4:  # not merely a character cut at the 4 kB boundary
            return "binary data"
    return TEXT


def _check_replace(path: Path, option: str, force: bool, kind: str) -> None:
    """Refuse to replace `path` (an existing file) unless `force` and it holds `kind`."""
    if path.is_dir():
        raise InputError(f"{option} {path}: that is a folder")
    found = file_kind(path)
    if found != kind:
        words = {TEXT: "a text file"}
        raise InputError(f"{option} {path}: the file exists and is {words.get(found, found)}, not {words.get(kind, kind)}: "
                         "refusing to overwrite it")
    if not force:
        raise InputError(f"{option} {path}: the file exists (--force replaces a previous run's output)")
    if not os.access(path, os.W_OK):
        raise InputError(f"{option} {path}: the file is not writable")


def output_file(path: Path, option: str, force: bool = False, kind: str | None = None) -> Path:
    """Check an output file before the work starts (module docstring); returns `path`.

    `kind` is what will be written (default: from the suffix, text for any suffix not in
    ``_SUFFIX_KINDS``).

    Raises
    ------
    InputError
        Naming `option`: a missing or unwritable folder, a folder given for a file, an existing
        file without `force`, or an existing file of another kind.
    """
    path = Path(path)
    folder = path.parent
    if not folder.is_dir():
        raise InputError(f"{option} {path}: the folder {folder} does not exist")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise InputError(f"{option} {path}: the folder {folder} is not writable")
    if path.exists():
        _check_replace(path, option, force, kind or _SUFFIX_KINDS.get(path.suffix.lower(), TEXT))
    return path


def output_folder(path: Path, option: str, force: bool = False, names: Iterable[str] = ()) -> Path:
    """Check an output folder before the work starts; returns `path`.

    A missing folder is created later (with its parents), so its nearest existing ancestor must be
    a writable folder. In an existing folder, any of the files `names` the command writes that
    already exists is checked as by :func:`output_file`.

    Raises
    ------
    InputError
        Naming `option`.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InputError(f"{option} {path}: that is a file, not a folder")
    if not path.exists():
        ancestor = path.parent
        while not ancestor.exists():
            ancestor = ancestor.parent
        if not ancestor.is_dir() or not os.access(ancestor, os.W_OK | os.X_OK):
            raise InputError(f"{option} {path}: cannot create the folder ({ancestor} is not a writable folder)")
        return path
    if not os.access(path, os.W_OK | os.X_OK):
        raise InputError(f"{option} {path}: the folder is not writable")
    existing = [path / name for name in names if (path / name).exists()]
    for file in existing:
        _check_replace(file, f"{option} {path}:", True, _SUFFIX_KINDS.get(file.suffix.lower(), TEXT))
    if existing and not force:
        raise InputError(f"{option} {path}: holds the output of a previous run ({existing[0].name}, ...; "
                         "--force replaces it)")
    return path


def worded_warning(message: warnings.WarningMessage) -> str:
    """A warning as the command line prints it: its words, without Python's file, line and class."""
    return f"gtsam-mig: warning: {message.message}"


def command(run: Callable[[argparse.Namespace], T]) -> Callable[[argparse.Namespace], T]:
    """Decorate a command's ``run`` function: Python's warnings become worded messages on stderr (each
    text once, after the work, with a count when repeated), and a progress bar's open line is
    ended before anything else is printed, including the error of a failed run."""

    @functools.wraps(run)
    def wrapped(args: argparse.Namespace) -> T:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")  # each occurrence recorded; counted below
            for hidden in (DeprecationWarning, PendingDeprecationWarning, ImportWarning, ResourceWarning):
                warnings.simplefilter("ignore", hidden)  # what Python hides by default stays hidden
            try:
                return run(args)
            finally:
                end_line()
                counts: dict[str, int] = {}
                for message in caught:
                    text = worded_warning(message)
                    counts[text] = counts.get(text, 0) + 1
                for text, n in counts.items():
                    print(text + (f" ({n} times)" if n > 1 else ""), file=sys.stderr)

    return wrapped
