"""Pairing replies with SYNCs by count, bounded by the bus's stamps (drivers.sync_pairing)."""

from __future__ import annotations

import pytest

from rtctl_drivers.sync_pairing import NONE, RESYNC_WINDOW_REPLIES, ReplyCount, SyncLog

LOG_SIZE, STALE = 32, 3


def syncs(n: int) -> SyncLog:
    """SYNC i sent at wall time i s, plant time i ms."""
    log = SyncLog(LOG_SIZE)
    for i in range(n):
        log.sent(float(i), i * 1e-3)
    return log


def test_a_reply_on_time_answers_the_sync_before_it():
    log = syncs(3)
    r = ReplyCount(log, STALE)
    assert r.answers(2.1) == 2
    assert log.plant_time(2) == 2e-3


def test_a_reply_that_lands_after_the_next_sync_still_answers_its_own():
    log = syncs(1)
    r = ReplyCount(log, STALE)
    assert r.answers(0.1) == 0
    log.sent(1.0, 1e-3)
    log.sent(2.0, 2e-3)
    assert r.answers(2.05) == 1  # SYNC 1's reply, one period late
    assert r.answers(2.06) == 2


def test_more_replies_than_syncs_are_discarded():
    log = syncs(1)
    r = ReplyCount(log, STALE)
    assert r.answers(0.1) == 0
    assert r.answers(0.2) == NONE  # a duplicate: no SYNC for it
    log.sent(1.0, 1e-3)
    assert r.answers(1.1) == 1


def test_a_reply_stamped_before_every_logged_sync_is_discarded():
    log = syncs(LOG_SIZE + 5)
    assert ReplyCount(log, STALE).answers(3.0) == NONE


def test_a_device_silent_below_the_stale_limit_is_late_and_at_it_lost():
    log = syncs(1)
    r = ReplyCount(log, STALE)
    assert r.answers(0.1) == 0
    for i in range(1, STALE):
        log.sent(float(i), i * 1e-3)
    assert r.answers(log.newest + 0.1) == 1  # late: the rest of the burst follows
    for i in range(STALE, 2 * STALE + 1):
        log.sent(float(i), i * 1e-3)
    assert r.answers(log.newest + 0.1) == log.newest  # stale: what it owed is lost


def test_a_sync_given_up_in_lockstep_is_not_answered_late():
    log = syncs(2)
    r = ReplyCount(log, STALE)
    assert r.answers(0.1) == 0
    r.lost(1)
    log.sent(2.0, 2e-3)
    assert r.answers(2.1) == 2


def test_a_lag_the_log_cannot_hold_is_refused():
    with pytest.raises(ValueError, match=r"max_lag must be in 1\.\.31"):
        ReplyCount(SyncLog(LOG_SIZE), LOG_SIZE)


def test_a_lost_reply_stops_holding_the_count_back_after_the_window():
    log = syncs(1)
    r = ReplyCount(log, STALE)
    assert r.answers(0.1) == 0
    log.sent(1.0, 1e-3)  # its reply is lost
    got = []
    for i in range(2, 2 + 2 * RESYNC_WINDOW_REPLIES + 3):
        log.sent(float(i), i * 1e-3)
        got.append((i, r.answers(i + 0.1)))
    # By the count each on-time reply answers the SYNC before its own, until a whole window
    # has seen none on time; from then on each answers its own.
    assert got[0] == (2, 1)
    assert all(j == i - 1 for i, j in got[:RESYNC_WINDOW_REPLIES - 2])
    assert all(j == i for i, j in got[2 * RESYNC_WINDOW_REPLIES:])
