"""Atomic file writes: write to a temporary sibling, fsync, then rename over the target.

An interrupted run therefore never leaves a half-written output file under its final name. JSON is
written strictly (RFC 8259): a NaN or infinite number becomes null, never the bare `NaN` that other
JSON readers reject.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any, Iterator


@contextlib.contextmanager
def atomic_path(target: str | os.PathLike, *, fsync: bool = True) -> Iterator[Path]:
    """Yield a temporary path next to `target`; on success rename it onto `target`.

    On an exception the temporary file is removed and `target` is left as it was. `fsync=False` skips
    flushing the data to disk before the rename (the rename stays atomic, so an interrupted process still
    never leaves a partial file under the target name; only a power loss can): for many small files of
    an output that is regenerated as a whole, such as sensor blobs.
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        if fsync:
            with open(tmp_path, "rb+") as fh:
                os.fsync(fh.fileno())
        os.replace(tmp_path, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        raise


def write_bytes_atomic(target: str | os.PathLike, data: bytes, *, fsync: bool = True) -> Path:
    """Write bytes atomically (see `atomic_path` for `fsync`); returns the target path."""
    with atomic_path(target, fsync=fsync) as tmp:
        tmp.write_bytes(data)
    return Path(target)


def write_text_atomic(target: str | os.PathLike, text: str) -> Path:
    """Write UTF-8 text atomically; returns the target path."""
    return write_bytes_atomic(target, text.encode("utf-8"))


def strict_json(obj: Any) -> Any:
    """`obj` with every non-finite float replaced by None and numpy scalars / arrays made plain Python."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: strict_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict_json(v) for v in obj]
    if hasattr(obj, "tolist") and hasattr(obj, "dtype"):  # numpy scalar or array
        return strict_json(obj.tolist())
    return obj


def dumps_json(obj: Any) -> str:
    """Strict JSON text (sorted keys, 2-space indent; NaN/inf as null; unknown objects as strings)."""
    return json.dumps(strict_json(obj), indent=2, sort_keys=True, default=str, allow_nan=False)


def write_json_atomic(target: str | os.PathLike, obj: Any) -> Path:
    """Write strict JSON (see `dumps_json`) atomically; returns the target path."""
    return write_text_atomic(target, dumps_json(obj) + "\n")
