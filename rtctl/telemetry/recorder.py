"""MCAP recording: one file per run, chunked and compressed, rotated by size.

Chunks are written as they fill, so a killed recorder loses at most the open chunk; the
file then lacks its summary and footer, and `read_recording` recovers every complete
chunk before the cut. A write that fails (disk full, I/O error) leaves the file at its
last whole write; `abort` then ends it with a footer in the space a small reserve file
kept, so that any MCAP reader reads what was written.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import struct
import time
from collections import Counter
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

from google.protobuf.json_format import MessageToDict
from google.protobuf.message import Error as ProtobufError
from google.protobuf.message import Message
from mcap import __version__ as mcap_version
from mcap.data_stream import RecordBuilder
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader
from mcap.records import DataEnd, Footer, Schema
from mcap.writer import MCAP0_MAGIC, CompressionType, Writer
from mcap_protobuf.decoder import DecoderFactory
from mcap_protobuf.schema import build_file_descriptor_set

from rtctl import __version__
from rtctl.errors import RtctlError
from rtctl.files import open_regular
from rtctl.telemetry import foxglove
from rtctl.telemetry.schema import SCHEMAS, TOPICS, encode

PROFILE = "rtctl"
LIBRARY = f"rtctl {__version__}; mcap {mcap_version}"

# Kept allocated beside the open file and freed to end it after a failed write: a footer
# is 50 bytes, and a full filesystem may have no block left for them.
RESERVE_BYTES = 64 << 10
MAX_RECORDING_BYTES = 1 << 32  # 16 files' worth at [telemetry] rotate_mb's default
MAX_MAGNITUDE = 1e12  # no field of a recording comes near it (1e12 us is 11 days)
MAX_INT_DIGITS = 20  # a message's integers are 64-bit: longer is damage, not a count


class _WholeWrites:
    """The file under the MCAP writer: a write either lands whole or not at all (the file
    is cut back to where it was), so the file always ends at a record boundary."""

    def __init__(self, path: Path) -> None:
        self.file = io.FileIO(path, "w")

    def write(self, data: bytes) -> int:
        start = self.file.tell()
        view = memoryview(data)
        try:
            while view:
                view = view[self.file.write(view):]
        except OSError:
            self.file.truncate(start)
            self.file.seek(start)
            raise
        return len(data)

    def tell(self) -> int:
        return self.file.tell()


class Recorder:
    def __init__(self, directory: str | Path, rig: str, rotate_bytes: int = 256 << 20,
                 chunk_bytes: int = 256 << 10,
                 metadata: dict[str, dict[str, str]] | None = None) -> None:
        """`metadata`: records every file of the run starts with (the caller's dict: what
        it adds goes into the next file too)."""
        self.dir = Path(directory)
        self.rig = rig
        self.rotate_bytes = rotate_bytes
        self.chunk_bytes = chunk_bytes
        self.files: list[Path] = []
        self._writer: Writer | None = None
        self._stream: _WholeWrites | None = None
        self._reserve: Path | None = None
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}  # per channel, from 1 in each file
        self._standing = metadata if metadata is not None else {}
        self._part = 0

    @property
    def path(self) -> Path | None:
        return self.files[-1] if self.files else None

    @property
    def is_open(self) -> bool:
        return self._writer is not None

    def open(self) -> Path:
        """A new file (and its reserve); an OSError leaves nothing open."""
        self.dir.mkdir(parents=True, exist_ok=True)
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        suffix = f"-{self._part}" if self._part else ""
        path = self.dir / f"{self.rig}-{stamp}{suffix}.mcap"
        while path in self.files:  # a new file after a failure, within the same second
            self._part += 1
            path = self.dir / f"{self.rig}-{stamp}-{self._part}.mcap"
        self._reserve = self.dir / f".{path.name}.reserve"
        try:
            fd = os.open(self._reserve, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            try:
                os.posix_fallocate(fd, 0, RESERVE_BYTES)
            finally:
                os.close(fd)
            self._stream = _WholeWrites(path)
            w = Writer(self._stream, chunk_size=self.chunk_bytes,
                       compression=CompressionType.ZSTD)
            w.start(profile=PROFILE, library=LIBRARY)
            schema_ids = {name: w.register_schema(name=name, encoding="jsonschema",
                                                  data=json.dumps(schema).encode())
                          for name, schema in SCHEMAS.items()}
            self._channels = {topic: w.register_channel(topic=topic, message_encoding="json",
                                                        schema_id=schema_ids[name])
                              for topic, name in TOPICS.items()}
            for topic, cls in foxglove.MESSAGES.items():
                sid = w.register_schema(
                    name=cls.DESCRIPTOR.full_name, encoding="protobuf",
                    data=build_file_descriptor_set(cls).SerializeToString())
                self._channels[topic] = w.register_channel(
                    topic=topic, message_encoding="protobuf", schema_id=sid)
            self._sequence = dict.fromkeys(self._channels, 0)
            for name, data in self._standing.items():
                w.add_metadata(name, data)
        except OSError:
            self._close()
            path.unlink(missing_ok=True)  # a file without its schemas is no recording
            raise
        self._writer = w
        self.files.append(path)
        return path

    def metadata(self, name: str, data: dict[str, str]) -> None:
        """A metadata record now, and in every later file of the run (rotation): the last
        one of each name stands."""
        assert self._writer is not None, "open() first"
        self._standing[name] = data
        self._writer.add_metadata(name, data)

    def write(self, topic: str, log_time_ns: int, obj: Any) -> None:
        """One message (a JSON object, or one of Foxglove's protobuf messages) into the open
        file; an OSError leaves it at its last whole write."""
        assert self._writer is not None and self._stream is not None, "open() first"
        data = obj.SerializeToString() if isinstance(obj, Message) else encode(obj)
        self._sequence[topic] += 1
        self._writer.add_message(self._channels[topic], log_time=log_time_ns,
                                 publish_time=log_time_ns, data=data,
                                 sequence=self._sequence[topic])
        if self._stream.tell() >= self.rotate_bytes:
            self._finish()
            self._part += 1
            self.open()

    def _finish(self) -> None:
        try:
            if self._writer is not None:
                self._writer.finish()
        except OSError:
            self.abort()
            raise
        self._close()

    def _close(self) -> None:
        self._writer = None
        if self._stream is not None:
            self._stream.file.close()
            self._stream = None
        self._drop_reserve()

    def _drop_reserve(self) -> None:
        if self._reserve is not None:
            with contextlib.suppress(OSError):  # gone already, with its directory
                self._reserve.unlink()
            self._reserve = None

    def abort(self) -> Path | None:
        """After a failed write: free the reserve, end the file where its last whole write
        ended with a footer (no summary: readers then read it through), close it."""
        path = self.path if self._stream is not None else None
        self._drop_reserve()
        if self._stream is not None:
            end = RecordBuilder()
            DataEnd(data_section_crc=0).write(end)
            Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(end)
            # Not even the reserve's room: the file stays cut at a record; read_recording
            # still reads it.
            with contextlib.suppress(OSError):
                self._stream.write(end.end() + MCAP0_MAGIC)
        self._close()
        return path

    def gone(self) -> bool:
        """The open file has been unlinked (its directory removed, say): writes go nowhere."""
        return self._stream is not None and os.fstat(self._stream.file.fileno()).st_nlink == 0

    def close(self) -> None:
        self._finish()


class RecordingError(RtctlError):
    """A file that is not a usable rtctl recording; the message names it and why."""


def read_recording(path: str | Path, need: Mapping[str, Iterable[str]] | None = None
                   ) -> Iterator[tuple[str, int, dict[str, Any]]]:
    """(topic, log_time_ns, message) for every message, oldest first, each as a dict (the
    protobuf ones by their field names); a file cut short by a killed recorder yields what
    its complete chunks hold and then stops. Anything else that is not a recording is a
    RecordingError naming the file, the message and the field: a file that is not a
    regular one or not MCAP, a message that does not decode, a message on one of rtctl's
    topics that is not an object of its schema's types (`check_message`), or one without
    a field `need` (topic -> field names) asks for."""
    need = need or {}
    protobuf = DecoderFactory()
    counts: Counter[str] = Counter()
    with open_regular(path, MAX_RECORDING_BYTES, "a recording (rotated at [telemetry] "
                      "rotate_mb)", lambda text: RecordingError(f"{path}: {text}")) as f:
        if f.read(len(MCAP0_MAGIC)) != MCAP0_MAGIC:
            raise RecordingError(f"{path}: not an MCAP file (its first bytes are not MCAP's "
                                 "magic)")
        f.seek(0)
        # File order: sorting by log time would read the whole file before the first
        # message, and a truncated file would then give nothing at all.
        messages = NonSeekingReader(f).iter_messages(log_time_order=False)
        while True:
            try:
                schema, channel, message = next(messages)
            except StopIteration:
                return
            # struct.error: a record header cut short (the file ends mid-record).
            except (McapError, EOFError, ValueError, OSError, struct.error):
                return
            topic = channel.topic
            counts[topic] += 1
            where = f"{path}: {topic} message {counts[topic]}"
            msg = _decode(where, schema, channel.message_encoding, message.data, protobuf)
            if not isinstance(msg, dict):
                raise RecordingError(f"{where}: a JSON {type(msg).__name__}, not an object")
            if topic in TOPICS:
                check_message(msg, SCHEMAS[TOPICS[topic]], where)
            for name in need.get(topic, ()):
                if name not in msg:
                    raise RecordingError(f"{where}: no field {name} (recorded by another "
                                         "version of rtctl, or not by rtctl)")
            yield topic, message.log_time, msg


def _decode(where: str, schema: Schema | None, encoding: str, data: bytes,
            protobuf: DecoderFactory) -> Any:
    if encoding == "protobuf":
        name = schema.name if schema is not None else "none"
        try:
            decode = protobuf.decoder_for(encoding, schema)
        # What building a descriptor pool from a file's bytes raises: a corrupt or
        # incomplete FileDescriptorSet, or one the pool cannot hold.
        except (ProtobufError, McapError, TypeError, KeyError) as exc:
            raise RecordingError(f"{where}: its protobuf schema {name!r} cannot be read: "
                                 f"{exc}") from None
        if decode is None:
            raise RecordingError(f"{where}: no protobuf schema (schema {name!r})")
        try:
            return MessageToDict(decode(data), preserving_proto_field_name=True)
        except ProtobufError as exc:
            raise RecordingError(f"{where}: not a {name} message: {exc}") from None
    try:
        return json.loads(data, parse_int=_json_int, parse_constant=_json_constant)
    except (ValueError, RecursionError) as exc:  # UnicodeDecodeError is a ValueError
        raise RecordingError(f"{where}: not a JSON message ({encoding!r}): {exc}") from None


def _json_int(digits: str) -> int:
    # Checked before int(): Python refuses to even print an int of 4300 digits.
    if len(digits.lstrip("-")) > MAX_INT_DIGITS:
        raise ValueError(f"an integer of {len(digits.lstrip('-'))} digits")
    return int(digits)


def _json_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a number a recording holds")


JSON_TYPE_TEXT = {"number": f"a number within +/-{MAX_MAGNITUDE:g}",
                  "integer": "an integer of 64 bits", "string": "a string",
                  "boolean": "true or false", "array": "an array"}


def check_message(msg: dict[str, Any], schema: dict[str, Any], where: str) -> None:
    """A message on one of rtctl's topics: the fields its schema has are of their type,
    numbers within +/-MAX_MAGNITUDE (so neither NaN nor an infinity)."""
    for name, spec in schema["properties"].items():
        if name in msg and not _is_a(msg[name], spec["type"]):
            raise RecordingError(f"{where}: field {name}: {_shown(msg[name])} is not "
                                 + JSON_TYPE_TEXT[spec["type"]])


def _is_a(value: Any, kind: str) -> bool:
    if kind in ("number", "integer") and isinstance(value, bool):
        return False
    if kind == "number":
        return isinstance(value, int | float) and -MAX_MAGNITUDE <= value <= MAX_MAGNITUDE
    if kind == "integer":
        return isinstance(value, int) and -(1 << 63) <= value < (1 << 63)
    return isinstance(value, {"string": str, "boolean": bool, "array": list}[kind])


def _shown(value: Any) -> str:
    text = json.dumps(value)
    return text if len(text) <= 40 else text[:37] + "..."
