"""Which SYNC each synchronous TPDO answers.

With transmission type 1 a device sends one TPDO per SYNC, in order, and the TPDO carries
no SYNC counter: so the loop counts. A device's next reply answers the SYNC after the one
its last reply answered. The bus's receive stamps bound the count: a reply cannot answer a
SYNC sent after it arrived (more replies than SYNCs: a duplicate, discarded). A count can
only say "late" where a reply was in fact lost, so it starts again from the newest SYNC
before the reply when
- the count would make the reply `max_lag` SYNCs late or more: the supervisor's stale
  limit, a silence it calls a stale device, whose replies are then lost, not late;
- by the count, each of RESYNC_WINDOW_REPLIES replies in a row came at least one SYNC
  late: a lost reply left the count behind (on a working bus no device is a whole period
  late for that long), and the count moves up by the smallest lag it saw.
The stamps are wall-clock (python-can's time.time(), or the kernel's receive time on
SocketCAN), the same clock as the SYNC's `wall_s`.
"""

from __future__ import annotations

RESYNC_WINDOW_REPLIES = 64
NONE = -1  # no SYNC: the reply answers none the loop still has (discarded)


class SyncLog:
    """The last `size` SYNCs sent (or, with the broadcast manager, seen), numbered from 0."""

    __slots__ = ("_due", "_plant", "_wall", "count", "size")

    def __init__(self, size: int) -> None:
        self.size = size
        self.count = 0
        self._wall = [0.0] * size
        self._plant = [0.0] * size
        self._due = [0.0] * size

    def sent(self, wall_s: float, plant_s: float, due_s: float | None = None) -> None:
        """A SYNC sent (or seen) at `wall_s`, sampled at plant time `plant_s`, in the
        schedule's slot due at `due_s` (a late cycle's SYNC is sampled after its slot;
        default: on time)."""
        i = self.count % self.size
        self._wall[i], self._plant[i] = wall_s, plant_s
        self._due[i] = plant_s if due_s is None else due_s
        self.count += 1

    @property
    def newest(self) -> int:
        return self.count - 1

    def plant_time(self, index: int) -> float:
        """The plant time (s) of SYNC `index`: the sample time of the replies to it."""
        return self._plant[index % self.size]

    def due_time(self, index: int) -> float:
        """The plant time (s) SYNC `index` was due on the schedule (a whole number of
        periods from any other's, however late it went out)."""
        return self._due[index % self.size]

    def newest_before(self, stamp_s: float) -> int:
        """The newest SYNC sent at or before a frame's stamp, NONE if none still logged."""
        oldest = max(0, self.count - self.size)
        n = self.count - 1
        while n >= oldest and self._wall[n % self.size] > stamp_s:
            n -= 1
        return n if n >= oldest else NONE


class ReplyCount:
    """One device's replies, each paired with the SYNC it answers."""

    __slots__ = ("_min_lag", "_seen", "last", "log", "max_lag")

    def __init__(self, log: SyncLog, max_lag: int) -> None:
        if not 0 < max_lag < log.size:
            raise ValueError(f"max_lag must be in 1..{log.size - 1} (the SYNCs logged), "
                             f"not {max_lag}")
        self.log = log
        self.max_lag = max_lag
        self.last = NONE  # the SYNC the last reply answered
        self._min_lag = max_lag
        self._seen = 0

    def answers(self, stamp_s: float) -> int:
        """The SYNC a reply stamped `stamp_s` answers, or NONE (discard it)."""
        newest = self.log.newest_before(stamp_s)
        if newest == NONE:
            return NONE
        j = newest if self.last == NONE else self.last + 1
        if j > newest:
            return NONE
        if newest - j >= self.max_lag:
            j = newest
        lag = newest - j
        if lag < self._min_lag:
            self._min_lag = lag
        self._seen += 1
        if self._seen >= RESYNC_WINDOW_REPLIES:
            j += self._min_lag
            self._min_lag, self._seen = self.max_lag, 0
        self.last = j
        return j

    def lost(self, index: int) -> None:
        """SYNC `index` went unanswered for good (in lockstep, where nothing is late)."""
        if index > self.last:
            self.last = index
