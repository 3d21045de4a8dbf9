"""A gain file's text, read with bounds and without numpy.

Kept apart from `gains` (the format, which needs numpy and scipy) so that `rtctl gains
install`, which only hands the text to the daemon, starts as light as `rtctl status`.
"""

from __future__ import annotations

from pathlib import Path
from typing import BinaryIO

from rtctl.errors import RtctlError
from rtctl.files import read_bounded

MAX_FILE_BYTES = 1 << 16  # 64 KiB: a K.json with its design record is about 10 kB


class GainFileError(RtctlError, ValueError):
    """A gain file that cannot be used; `field` names the offending entry."""

    def __init__(self, source: str, field_name: str, message: str) -> None:
        super().__init__(f"{source}: {field_name}: {message}")
        self.source = source
        self.field = field_name


def read_text(path: str | Path) -> str:
    """A gain file's text, bounded (`read_bounded`)."""
    source = str(path)
    data = read_bounded(path, MAX_FILE_BYTES, "a gain file (a few kB)",
                        lambda text: GainFileError(source, "file", text))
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
