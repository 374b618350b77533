"""JSON read strictly: what :mod:`json` silently accepts or lets escape becomes a FileFormatError.

* a key given twice in one object (``json.loads`` keeps the last one);
* nesting too deep for the parser (``RecursionError``);
* text that is not UTF-8 (RFC 8259 requires it; a UTF-16 file would raise ``UnicodeDecodeError``);
* an unknown (e.g. misspelled) key in a document whose keys are fixed, named with the closest
  valid key -- ``"intial_point"`` would otherwise be ignored and the run go on without it.
"""

from __future__ import annotations

import difflib
import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from gtsam_mig.plumbing.errors import FileFormatError


def loads(text: str, path: str | Path | None = None) -> Any:
    """Parse JSON text, refusing repeated keys and too deep nesting.

    Raises
    ------
    FileFormatError
        Invalid JSON (with its line), a repeated key (named), or too deep nesting.
    """
    def unique(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
        seen: set[str] = set()
        for key, _ in pairs:
            if key in seen:
                raise FileFormatError(f"JSON key {key!r} is given twice in one object", path)
            seen.add(key)
        return dict(pairs)

    try:
        return json.loads(text, object_pairs_hook=unique)
    except json.JSONDecodeError as exc:
        raise FileFormatError(f"not valid JSON: {exc.msg}", path, exc.lineno) from exc
    except RecursionError:
        raise FileFormatError("JSON nested too deeply", path) from None


def load(path: str | Path) -> Any:
    """Read and parse a UTF-8 JSON file with :func:`loads`.

    Raises
    ------
    FileFormatError
        Unreadable, not UTF-8, or as :func:`loads`.
    """
    try:
        text = Path(path).read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise FileFormatError(f"cannot read the file: {exc}", path) from exc
    except UnicodeDecodeError as exc:
        raise FileFormatError(f"not UTF-8 text (JSON must be UTF-8): {exc.reason} at byte {exc.start}", path) from None
    return loads(text, path)


def check_keys(entry: Mapping[str, Any], allowed: Iterable[str], where: str) -> None:
    """Refuse keys of `entry` outside `allowed`, naming the closest valid one.

    Raises
    ------
    FileFormatError
        ``where: unknown key 'intial_point' (did you mean 'initial_point'?; valid: ...)``.
    """
    valid = sorted(allowed)
    for key in entry:
        if key not in valid:
            close = difflib.get_close_matches(str(key), valid, n=1, cutoff=0.6)
            hint = f"did you mean {close[0]!r}? " if close else ""
            raise FileFormatError(f"{where}: unknown key {key!r} ({hint}valid keys: {', '.join(valid)})")


def boolean(value: Any, where: str) -> bool:
    """A JSON true/false; the string "false" or the number 0 would otherwise pass as a flag."""
    if not isinstance(value, bool):
        raise FileFormatError(f"{where} must be true or false, got {value!r}")
    return value
