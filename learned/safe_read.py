"""Reading a file the project did not just write (a checkpoint's, a result file) without trusting
it to be one: a regular file after following symlinks, of a bounded size, read at most that many
bytes. A folder, a device (``/dev/zero`` would be read until memory runs out), a pipe (whose
open would block), a dangling symlink or a symlink loop is refused with what it is.

Torch-free and small: ``ctrlbox.learned.checkpoint`` and ``ctrlbox.analysis.result_files`` both
read through it.
"""

from __future__ import annotations

import os
import stat


class UnusableFileError(ValueError):
    """Something is at the path but it cannot be read as a file; ``reason`` says what."""

    def __init__(self, path: str | os.PathLike, reason: str) -> None:
        self.path, self.reason = os.fspath(path), reason
        super().__init__(f"{self.path} {reason}")


def _kind(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "a folder"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISFIFO(mode):
        return "a pipe"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def _size(n: int) -> str:
    return f"{n / (1 << 20):.1f} MiB" if n >= 1 << 20 else f"{n} bytes"


def read_file(path: str | os.PathLike, max_bytes: int) -> bytes | None:
    """The bytes of the regular file at ``path`` (symlinks followed), None where nothing is.

    Raises :class:`UnusableFileError` for a folder, device, pipe or socket, a dangling symlink or a
    symlink loop, a file over ``max_bytes``, or one that cannot be read (its ``reason`` is the
    text after the path: "is a folder, not a file"). The file is opened without blocking and read
    at most ``max_bytes`` + 1 bytes, so a file that grows meanwhile is refused too.
    """
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        if os.path.islink(path):
            raise UnusableFileError(
                path, f"is a symlink to nothing ({os.readlink(path)})"
            ) from None
        return None
    except OSError as exc:
        raise UnusableFileError(path, f"cannot be read: {exc.strerror or exc}") from None
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise UnusableFileError(path, f"is {_kind(info.st_mode)}, not a file")
        if info.st_size > max_bytes:
            raise UnusableFileError(
                path, f"is {_size(info.st_size)}, more than the {_size(max_bytes)} read at most"
            )
        chunks, size = [], 0
        while size <= max_bytes:
            chunk = os.read(fd, min(1 << 20, max_bytes + 1 - size))
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
        if size > max_bytes:
            raise UnusableFileError(path, f"grew past the {_size(max_bytes)} read at most")
        return b"".join(chunks)
    except OSError as exc:
        raise UnusableFileError(path, f"cannot be read: {exc.strerror or exc}") from None
    finally:
        os.close(fd)


def check_file(path: str | os.PathLike, max_bytes: int) -> bool:
    """Whether a regular file of at most ``max_bytes`` is at ``path`` (symlinks followed), for a
    reader that opens it by path itself (ONNX Runtime); False where nothing is, and
    :class:`UnusableFileError` for what :func:`read_file` refuses."""
    try:
        info = os.stat(path)
    except FileNotFoundError:
        if os.path.islink(path):
            raise UnusableFileError(
                path, f"is a symlink to nothing ({os.readlink(path)})"
            ) from None
        return False
    except OSError as exc:
        raise UnusableFileError(path, f"cannot be read: {exc.strerror or exc}") from None
    if not stat.S_ISREG(info.st_mode):
        raise UnusableFileError(path, f"is {_kind(info.st_mode)}, not a file")
    if info.st_size > max_bytes:
        raise UnusableFileError(
            path, f"is {_size(info.st_size)}, more than the {_size(max_bytes)} read at most"
        )
    return True
