"""The telemetry ring's seqlock: a reader the writer laps loses records, never reads half of
one. The writer runs in another process, as the loop does, so the two truly overlap."""

from __future__ import annotations

import multiprocessing as mp
import time

import numpy as np

from rtctl.ring import FIELDS, Ring, RingReader, RingWriter

CAPACITY = 8  # small: the writer laps the reader all the time
WRITES = 400_000
READ_S = 20.0  # at most; the writer's count ends the test first on any host


NARROW = 251  # the 8- and 16-bit fields carry n mod this; the wide ones n itself (< 2**24)


def record(n: int) -> list[int]:
    """Record n's fields after `seq`: a record mixed from two writes shows it."""
    return [n % NARROW if fmt in "BH" else n for _, fmt, _ in FIELDS[1:]]


def write_records(name: str, count: int) -> None:
    ring = Ring.attach(name)
    writer = RingWriter(ring)
    for n in range(1, count + 1):
        writer.write(*record(n))
    ring.close()


def test_a_reader_lapped_by_the_writer_loses_records_and_never_reads_half_of_one():
    ring = Ring.create(capacity=CAPACITY)
    reader = RingReader(ring)
    writer = mp.get_context("spawn").Process(target=write_records, args=(ring.name, WRITES))
    writer.start()
    records = torn = 0
    end = time.monotonic() + READ_S
    try:
        while writer.is_alive() and time.monotonic() < end:
            out = reader.read()
            if len(out) == 0:
                continue
            records += len(out)
            got = np.stack([out[name].astype(np.int64) for name, *_ in FIELDS[1:]])
            want = np.array([record(int(n)) for n in out["seq"]]).T
            torn += int((got != want).any(axis=0).sum())
        writer.join(timeout=READ_S)
    finally:
        if writer.is_alive():
            writer.kill()
        ring.close()
    assert writer.exitcode == 0, f"the writer process ended with {writer.exitcode}"
    assert torn == 0, f"{torn} of {records} records read were half of one write, half another"
    assert records > 0 and reader.lost > 0, (
        f"the writer never lapped the reader ({records} read, {reader.lost} lost): the test "
        "proved nothing")
