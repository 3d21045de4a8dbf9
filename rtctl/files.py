"""Files read and written safely: only regular files, bounded, opened without ever
hanging on a FIFO; and atomic writes (a reader sees the old file or the new one, never
half of one)."""

from __future__ import annotations

import os
import stat
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

from rtctl.errors import RtctlError


def open_regular(path: str | Path, limit: int, what: str,
                 error: Callable[[str], RtctlError]) -> BinaryIO:
    """A file open for reading, only if it is a regular file of at most `limit` bytes (a
    FIFO, a device or a directory refused, with what it is). `error(text)` is what is
    raised, `what` names the kind of file in it; the caller closes the file."""
    try:
        # O_NONBLOCK: opening a FIFO with no writer must not hang; fstat below refuses it.
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError as exc:
        raise error(f"cannot read: {exc.strerror}") from None
    try:
        mode, size = (st := os.fstat(fd)).st_mode, st.st_size
        if not stat.S_ISREG(mode):
            raise error(f"not a regular file: {_file_kind(mode)}")
        if size > limit:
            raise error(f"{size} bytes, over the limit of {limit} bytes for {what}")
        return os.fdopen(fd, "rb")
    except OSError as exc:
        os.close(fd)
        raise error(f"cannot read: {exc.strerror}") from None
    except BaseException:
        os.close(fd)
        raise


def read_bounded(path: str | Path, limit: int, what: str,
                 error: Callable[[str], RtctlError]) -> bytes:
    """A small file's bytes (`open_regular`), never more than `limit` + 1 bytes read (a
    file that grows while it is read)."""
    with open_regular(path, limit, what, error) as f:
        try:
            data = f.read(limit + 1)
        except OSError as exc:
            raise error(f"cannot read: {exc.strerror}") from None
    if len(data) > limit:
        raise error(f"over the limit of {limit} bytes for {what}")
    return data


def write_atomically(path: str | Path, text: str, error: Callable[[str], RtctlError]) -> None:
    """Write `text` to a temporary file beside `path`, fsync it, rename it over `path`;
    `error(text)` is what is raised when the disk refuses."""
    path = Path(path)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent or ".")
    except OSError as exc:
        raise error(f"cannot write: {exc.strerror}") from None
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        Path(tmp).unlink(missing_ok=True)
        raise error(f"cannot write: {exc.strerror}") from None
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _file_kind(mode: int) -> str:
    kinds = ((stat.S_ISDIR, "a directory"), (stat.S_ISCHR, "a character device"),
             (stat.S_ISBLK, "a block device"), (stat.S_ISFIFO, "a FIFO"),
             (stat.S_ISSOCK, "a socket"))
    return next((text for test, text in kinds if test(mode)), f"mode {mode:o}")
