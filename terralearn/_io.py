"""Atomic file writes: a temporary file beside the target, then a rename."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def atomic_write(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that a reader sees the old file or the new one, never
    a half-written one (an interrupted write leaves no temporary file behind). The file
    gets the permissions a plain ``open`` would give it (``mkstemp``'s are owner-only), or
    keeps those of the file it replaces."""
    path = Path(path)
    try:
        mode = path.stat().st_mode & 0o777
    except FileNotFoundError:
        mask = os.umask(0o022)  # read it (the only way), then put it back
        os.umask(mask)
        mode = 0o666 & ~mask
    handle, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(handle, "wb") as f:
            f.write(data)
            os.fchmod(f.fileno(), mode)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def checked_header(path, header, file_format: str, version: int, what: str) -> dict:
    """``header`` (a saved file's decoded JSON header) if it names ``file_format`` at
    ``version``; otherwise ``ValueError`` naming the file as not a ``what``."""
    if not isinstance(header, dict) or header.get("format") != file_format:
        raise ValueError(f"{path}: not a {what}")
    if header.get("version") != version:
        raise ValueError(f"{path}: unsupported {what} version {header.get('version')}")
    return header
