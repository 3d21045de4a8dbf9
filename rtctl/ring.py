"""A shared-memory ring of fixed-size cycle records: one writer (the loop), any readers.

The writer never blocks, locks or allocates: it packs a record into its slot with a
precompiled struct and publishes it by sequence number. A slot carries its own sequence
number, a seqlock: 0 while the slot is written, its number once the data is in. A reader
checks the slots' numbers before and after its copy; a slot the writer lapped or was
writing shows another number in one of the two, and that record is lost, counted, never
half-read.
Layout: a 64-byte header (u64 head sequence, u32 capacity, u32 record size), then slots.
"""

from __future__ import annotations

import contextlib
import struct
from dataclasses import dataclass
from multiprocessing import shared_memory

import numpy as np

# One cycle. The order is the struct's and the dtype's; keep the two in step.
FIELDS = (
    ("seq", "Q", np.uint64),
    ("t_s", "d", np.float64),  # loop time: CLOCK_MONOTONIC, or k*T in lockstep
    ("x_c_m", "d", np.float64),
    ("xdot_c_mps", "d", np.float64),
    ("theta_rad", "d", np.float64),
    ("thetadot_radps", "d", np.float64),
    # The encoders as read (held when a reply is missing; /timing says which): what
    # `rtctl identify` fits, where x̂ above is the estimator's.
    ("x_c_measured_m", "d", np.float64),
    ("theta_measured_rad", "d", np.float64),
    ("u_Nm", "d", np.float64),  # K x̂, plus the excitation and the deadzone's inverse
    ("excitation_Nm", "d", np.float64),  # `rtctl identify --excite`'s share of u
    ("torque_cmd_Nm", "d", np.float64),  # what went out, after the supervisor and the clamp
    ("torque_actual_Nm", "d", np.float64),  # 0x6077 as the drive reports it
    ("xPx", "d", np.float64),
    ("wake_error_us", "f", np.float32),
    ("sync_to_tpdo_us", "f", np.float32),
    ("compute_us", "f", np.float32),
    ("send_us", "f", np.float32),
    ("statusword", "H", np.uint16),
    ("controlword", "H", np.uint16),
    ("mode", "B", np.uint8),
    ("cause", "B", np.uint8),
    ("flags", "H", np.uint16),
    ("gains_version", "I", np.uint32),
)
FLAG_DRIVE_MISSING, FLAG_ENCODER_MISSING, FLAG_LATE, FLAG_SATURATED = 1, 2, 4, 8
# The reply used answered an earlier SYNC than the cycle's; a reply was discarded.
FLAG_DRIVE_CROSSED, FLAG_ENCODER_CROSSED, FLAG_DISCARDED = 16, 32, 64

RECORD = struct.Struct("<" + "".join(f[1] for f in FIELDS))
DTYPE = np.dtype({"names": [f[0] for f in FIELDS], "formats": [f[2] for f in FIELDS],
                  "offsets": [struct.calcsize("<" + "".join(f[1] for f in FIELDS[:i]))
                              for i in range(len(FIELDS))], "itemsize": RECORD.size})
WRITTEN = tuple(f[0] for f in FIELDS[1:])  # what `RingWriter.write` takes, in order


def record_values(**given: float) -> tuple[float, ...]:
    """A record for `RingWriter.write` by field name, zero where not given (benchmarks and
    tests: the loop passes its fields in order)."""
    unknown = set(given) - set(WRITTEN)
    if unknown:
        raise ValueError(f"not ring fields: {sorted(unknown)}")
    return tuple(given.get(name, 0) for name in WRITTEN)


HEADER = struct.Struct("<QII")
HEADER_SIZE = 64
SEQ = struct.Struct("<Q")


class Ring:
    """The shared memory itself; `create` in the loop's process, `attach` elsewhere."""

    def __init__(self, shm: shared_memory.SharedMemory, owner: bool) -> None:
        self.shm = shm
        self.owner = owner
        _, self.capacity, size = HEADER.unpack_from(shm.buf, 0)
        if size != RECORD.size:
            raise ValueError(f"ring {shm.name}: record size {size}, this rtctl writes "
                             f"{RECORD.size}: a different version?")

    @classmethod
    def create(cls, capacity: int = 1 << 16, name: str | None = None) -> Ring:
        shm = shared_memory.SharedMemory(name=name, create=True,
                                         size=HEADER_SIZE + capacity * RECORD.size)
        HEADER.pack_into(shm.buf, 0, 0, capacity, RECORD.size)
        return cls(shm, owner=True)

    @classmethod
    def attach(cls, name: str) -> Ring:
        # Python < 3.13 registers attached segments with the resource tracker too, which
        # would unlink the writer's ring when a reader exits; only the creator owns it.
        from multiprocessing import resource_tracker
        shm = shared_memory.SharedMemory(name=name)
        with contextlib.suppress(Exception):  # a tracker that does not know it
            resource_tracker.unregister(shm._name, "shared_memory")
        return cls(shm, owner=False)

    @property
    def name(self) -> str:
        return self.shm.name

    def head(self) -> int:
        return SEQ.unpack_from(self.shm.buf, 0)[0]

    def close(self) -> None:
        self.shm.close()
        if self.owner:
            self.shm.unlink()


class RingWriter:
    """The loop's side: `write(*fields)` with fields after `seq` in FIELDS order."""

    def __init__(self, ring: Ring) -> None:
        self.buf = ring.shm.buf
        self.capacity = ring.capacity
        self.seq = ring.head()
        self._pack = RECORD.pack_into
        self._seq_pack = SEQ.pack_into

    def write(self, *fields: float) -> None:
        seq = self.seq + 1
        off = HEADER_SIZE + (seq % self.capacity) * RECORD.size
        self._seq_pack(self.buf, off, 0)  # the slot is being written
        self._pack(self.buf, off, 0, *fields)
        self._seq_pack(self.buf, off, seq)  # after the data: the slot is whole
        self._seq_pack(self.buf, 0, seq)  # published
        self.seq = seq


@dataclass
class RingReader:
    """A reader's side: `read()` returns the records since the last call, oldest first."""

    ring: Ring
    next_seq: int = 1
    lost: int = 0

    def __post_init__(self) -> None:
        self.view = np.ndarray((self.ring.capacity,), dtype=DTYPE, buffer=self.ring.shm.buf,
                               offset=HEADER_SIZE)

    def read(self, max_records: int | None = None) -> np.ndarray:
        head = self.ring.head()
        cap = self.ring.capacity
        first = max(self.next_seq, head - cap + 2)  # the slot after head may be mid-write
        if first > self.next_seq:
            self.lost += first - self.next_seq
        last = head if max_records is None else min(head, first + max_records - 1)
        if last < first:
            return self.view[:0].copy()
        want = np.arange(first, last + 1)
        idx = want % cap
        out = self.view[idx].copy()
        # The writer may have lapped slots while they were copied, or be writing one: its
        # number differs before (in the copy) or after (read again now). Those are lost.
        ok = (out["seq"] == want) & (self.view["seq"][idx] == want)
        if not ok.all():
            self.lost += int((~ok).sum())
            out = out[ok]
        self.next_seq = last + 1
        return out
