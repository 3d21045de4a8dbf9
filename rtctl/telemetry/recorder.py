"""MCAP recording: one file per run, chunked and compressed, rotated by size.

Chunks are written as they fill, so a killed recorder loses at most the open chunk; the
file then lacks its summary and footer, and `read_recording` recovers every complete
chunk before the cut.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader
from mcap.writer import CompressionType, Writer

from rtctl.telemetry.schema import SCHEMAS, TOPICS, encode


class Recorder:
    def __init__(self, directory: str | Path, rig: str, rotate_bytes: int = 256 << 20,
                 chunk_bytes: int = 256 << 10) -> None:
        self.dir = Path(directory)
        self.rig = rig
        self.rotate_bytes = rotate_bytes
        self.chunk_bytes = chunk_bytes
        self.files: list[Path] = []
        self._writer: Writer | None = None
        self._stream = None
        self._channels: dict[str, int] = {}
        self._part = 0

    @property
    def path(self) -> Path | None:
        return self.files[-1] if self.files else None

    def open(self) -> Path:
        self.dir.mkdir(parents=True, exist_ok=True)
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        suffix = f"-{self._part}" if self._part else ""
        path = self.dir / f"{self.rig}-{stamp}{suffix}.mcap"
        self._stream = open(path, "wb")  # noqa: SIM115 - closed in _finish
        w = Writer(self._stream, chunk_size=self.chunk_bytes, compression=CompressionType.ZSTD)
        w.start(profile="", library="rtctl")
        schema_ids = {name: w.register_schema(name=name, encoding="jsonschema",
                                              data=json.dumps(schema).encode())
                      for name, schema in SCHEMAS.items()}
        self._channels = {topic: w.register_channel(topic=topic, message_encoding="json",
                                                    schema_id=schema_ids[name])
                          for topic, name in TOPICS.items()}
        self._writer = w
        self.files.append(path)
        return path

    def write(self, topic: str, log_time_ns: int, obj: Any) -> None:
        if self._writer is None:
            self.open()
        assert self._writer is not None
        self._writer.add_message(self._channels[topic], log_time=log_time_ns,
                                 publish_time=log_time_ns, data=encode(obj))
        if self._stream.tell() >= self.rotate_bytes:
            self._finish()
            self._part += 1
            self.open()

    def _finish(self) -> None:
        if self._writer is not None:
            self._writer.finish()
            self._writer = None
        if self._stream is not None:
            self._stream.close()
            self._stream = None

    def close(self) -> None:
        self._finish()


def read_recording(path: str | Path) -> Iterator[tuple[str, int, dict[str, Any]]]:
    """(topic, log_time_ns, message) for every message, oldest first; a file cut short by
    a killed recorder yields what its complete chunks hold and then stops."""
    with open(path, "rb") as f:
        reader = NonSeekingReader(f)
        try:
            # File order: sorting by log time would read the whole file before the first
            # message, and a truncated file would then give nothing at all.
            for _schema, channel, message in reader.iter_messages(log_time_order=False):
                yield channel.topic, message.log_time, json.loads(message.data)
        except (McapError, EOFError, ValueError, OSError):
            return
