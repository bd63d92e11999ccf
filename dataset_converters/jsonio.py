"""Reading JSON / gzipped JSON / JSONL source files with errors that name the file and line."""

from __future__ import annotations

import gzip
import json
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from .errors import SourceError


def read_json(path: str | Path) -> Any:
    """Parse a ``.json`` or ``.json.gz`` file."""
    path = Path(path)
    if not path.is_file():
        raise SourceError(path, "file not found")
    try:
        if path.name.endswith(".gz"):
            with gzip.open(path, "rt", encoding="utf-8") as f:
                return json.load(f)
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except (EOFError, gzip.BadGzipFile, zlib.error) as exc:
        raise SourceError(path, f"truncated or corrupt gzip ({type(exc).__name__}: {exc})") from None
    except json.JSONDecodeError as exc:
        raise SourceError(path, f"invalid JSON at line {exc.lineno} column {exc.colno}: {exc.msg}") from None
    except UnicodeDecodeError as exc:
        raise SourceError(path, f"not UTF-8 text ({exc})") from None


def iter_jsonl(path: str | Path) -> Iterator[tuple[int, dict | SourceError]]:
    """Yield ``(line_number, record)`` per non-empty line; a malformed line yields a SourceError instead.

    Malformed lines are handed back rather than raised so that the caller can skip or stop per record.
    """
    path = Path(path)
    if not path.is_file():
        raise SourceError(path, "file not found")
    with open(path, encoding="utf-8", errors="strict") as f:
        for lineno, line in enumerate(f, start=1):
            if not line.strip():
                continue
            try:
                record = json.loads(line)
            except json.JSONDecodeError as exc:
                yield lineno, SourceError(f"{path}:{lineno}", f"malformed JSON line ({exc.msg} at column {exc.colno})")
                continue
            if not isinstance(record, dict):
                yield lineno, SourceError(f"{path}:{lineno}", f"expected a JSON object, got {type(record).__name__}")
                continue
            yield lineno, record


def require(record: dict, key: str, where: str | Path, types: type | tuple[type, ...] | None = None) -> Any:
    """``record[key]``, or a SourceError naming ``where``, the missing/mistyped field and what was expected."""
    if key not in record:
        raise SourceError(where, f"missing field '{key}'")
    value = record[key]
    if types is not None and not isinstance(value, types):
        names = types.__name__ if isinstance(types, type) else " or ".join(t.__name__ for t in types)
        raise SourceError(where, f"field '{key}' should be {names}, got {type(value).__name__}")
    return value
