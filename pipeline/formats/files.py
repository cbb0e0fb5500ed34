"""Reading input files so that every problem is an InputError naming the file (and the line)."""

from __future__ import annotations

import os
from pathlib import Path

from pipeline.errors import InputError


def read_input_bytes(path: str | os.PathLike[str]) -> bytes:
    """The bytes of ``path``; a missing or unreadable file is an InputError naming it."""
    try:
        return Path(path).read_bytes()
    except FileNotFoundError:
        raise InputError(path, "file not found") from None
    except OSError as exc:
        raise InputError(path, f"cannot read: {exc.strerror or exc}") from None


def read_input_text(path: str | os.PathLike[str]) -> str:
    """``path`` decoded as UTF-8 (a byte-order mark allowed); invalid UTF-8 is an InputError naming the line."""
    data = read_input_bytes(path)
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data[:exc.start].count(b"\n") + 1
        raise InputError(f"{path}:{line}", f"not UTF-8 text (byte {exc.start})") from None
