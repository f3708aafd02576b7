"""Reading a TOML file a user wrote (a rig's parameters, an experiment): its table and its lines,
so that a message can name the line; anything unreadable is one line naming the file."""

from __future__ import annotations

import os
import tomllib
from pathlib import Path
from typing import Any


def read_toml(
    path: str | os.PathLike,
    what: str,
    error: type[Exception] = ValueError,
    max_bytes: int | None = None,
) -> tuple[dict[str, Any], list[str]]:
    """The table of the TOML file ``path`` and its lines. A missing or unreadable file, one
    larger than ``max_bytes``, one that is not text and one that is not TOML raise ``error``
    whose message names the file and ``what`` it should be (``parameter file``)."""
    path = Path(path)
    try:
        if max_bytes is not None and path.stat().st_size > max_bytes:
            raise error(f"{path} is larger than a {what} ({max_bytes} B)")
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise error(f"cannot read {what} {path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise error(f"{path} is not a text (TOML) {what}") from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{path}: not valid TOML: {exc}") from None
    return raw, text.splitlines()
