"""Which SYNC each synchronous TPDO answers.

With transmission type 1 a device sends one TPDO per SYNC, in order, and the TPDO carries
no SYNC counter: so the loop counts. A device's next reply answers the SYNC after the one
its last reply answered. The bus's receive stamps bound the count: a reply cannot answer a
SYNC sent after it arrived (more replies than SYNCs: a duplicate, discarded). Counting
starts again from the newest SYNC before the reply when
- the count would make the reply more than MAX_LAG_SYNCS SYNCs late: the device was
  silent and its replies are lost, not late;
- by the count, each of RESYNC_WINDOW_REPLIES replies in a row came at least one SYNC late: a
  reply was lost and left the count behind (on a working bus no device is a whole period
  late for that long), and the count moves up by the smallest lag it saw.
The stamps are wall-clock (python-can's time.time(), or the kernel's receive time on
SocketCAN), the same clock as the SYNC's `wall_s`.
"""

from __future__ import annotations

MAX_LAG_SYNCS = 16
RESYNC_WINDOW_REPLIES = 64
LOG_SIZE = 32  # SYNCs remembered: more than MAX_LAG_SYNCS, so a lagging reply's SYNC is here
NONE = -1  # no SYNC: the reply answers none the loop still has (discarded)


class SyncLog:
    """The SYNCs sent (or, with the broadcast manager, seen), numbered from 0."""

    __slots__ = ("_plant", "_wall", "count")

    def __init__(self) -> None:
        self.count = 0
        self._wall = [0.0] * LOG_SIZE
        self._plant = [0.0] * LOG_SIZE

    def sent(self, wall_s: float, plant_s: float) -> None:
        i = self.count % LOG_SIZE
        self._wall[i], self._plant[i] = wall_s, plant_s
        self.count += 1

    @property
    def newest(self) -> int:
        return self.count - 1

    def plant_time(self, index: int) -> float:
        """The plant time (s) of SYNC `index`: the sample time of the replies to it."""
        return self._plant[index % LOG_SIZE]

    def newest_before(self, stamp_s: float) -> int:
        """The newest SYNC sent at or before a frame's stamp, NONE if none still logged."""
        oldest = max(0, self.count - LOG_SIZE)
        n = self.count - 1
        while n >= oldest and self._wall[n % LOG_SIZE] > stamp_s:
            n -= 1
        return n if n >= oldest else NONE


class ReplyCount:
    """One device's replies, each paired with the SYNC it answers."""

    __slots__ = ("_min_lag", "_seen", "last", "log")

    def __init__(self, log: SyncLog) -> None:
        self.log = log
        self.last = NONE  # the SYNC the last reply answered
        self._min_lag = MAX_LAG_SYNCS
        self._seen = 0

    def answers(self, stamp_s: float) -> int:
        """The SYNC a reply stamped `stamp_s` answers, or NONE (discard it)."""
        newest = self.log.newest_before(stamp_s)
        if newest == NONE:
            return NONE
        j = newest if self.last == NONE else self.last + 1
        if j > newest:
            return NONE
        if newest - j > MAX_LAG_SYNCS:
            j = newest
        lag = newest - j
        if lag < self._min_lag:
            self._min_lag = lag
        self._seen += 1
        if self._seen >= RESYNC_WINDOW_REPLIES:
            j += self._min_lag
            self._min_lag, self._seen = MAX_LAG_SYNCS, 0
        self.last = j
        return j
