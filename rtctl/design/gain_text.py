"""A gain file's text, read with bounds and without numpy.

Kept apart from `gains` (the format, which needs numpy and scipy) so that `rtctl gains
install`, which only hands the text to the daemon, starts as light as `rtctl status`.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path
from typing import BinaryIO

from rtctl.errors import RtctlError

MAX_FILE_BYTES = 1 << 16  # 64 KiB: a K.json with its design record is about 10 kB


class GainFileError(RtctlError, ValueError):
    """A gain file that cannot be used; `field` names the offending entry."""

    def __init__(self, source: str, field_name: str, message: str) -> None:
        super().__init__(f"{source}: {field_name}: {message}")
        self.source = source
        self.field = field_name


def read_text(path: str | Path) -> str:
    """A gain file's text, bounded: only a regular file, refused over MAX_FILE_BYTES before it
    is read, and never more than MAX_FILE_BYTES + 1 bytes read (a file that grows, /dev/zero)."""
    source = str(path)
    try:
        # O_NONBLOCK: opening a FIFO with no writer must not hang; stat below refuses it.
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError as exc:
        raise GainFileError(source, "file", f"cannot read: {exc.strerror}") from None
    try:
        mode, size = (st := os.fstat(fd)).st_mode, st.st_size
        if not stat.S_ISREG(mode):
            raise GainFileError(source, "file", f"not a regular file: {_file_kind(mode)}")
        if size > MAX_FILE_BYTES:
            raise GainFileError(source, "file", f"{size} bytes, over the limit of "
                                f"{MAX_FILE_BYTES} bytes for a gain file (a few kB)")
        with os.fdopen(os.dup(fd), "rb") as f:
            data = f.read(MAX_FILE_BYTES + 1)
    except OSError as exc:
        raise GainFileError(source, "file", f"cannot read: {exc.strerror}") from None
    finally:
        os.close(fd)
    return decode(data, source)


def read_stream(stream: BinaryIO, source: str = "<stdin>") -> str:
    """A gain file's text from a stream (stdin), read to at most MAX_FILE_BYTES + 1 bytes."""
    try:
        data = stream.read(MAX_FILE_BYTES + 1)
    except OSError as exc:
        raise GainFileError(source, "file", f"cannot read: {exc.strerror}") from None
    return decode(data, source)


def decode(data: bytes, source: str) -> str:
    if len(data) > MAX_FILE_BYTES:
        raise GainFileError(source, "file", f"over the limit of {MAX_FILE_BYTES} bytes for a "
                            "gain file (a few kB)")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise GainFileError(source, "file", f"not UTF-8 text: byte 0x{data[exc.start]:02x} at "
                            f"offset {exc.start}") from None


def _file_kind(mode: int) -> str:
    kinds = ((stat.S_ISDIR, "a directory"), (stat.S_ISCHR, "a character device"),
             (stat.S_ISBLK, "a block device"), (stat.S_ISFIFO, "a FIFO"),
             (stat.S_ISSOCK, "a socket"))
    return next((text for test, text in kinds if test(mode)), f"mode {mode:o}")
