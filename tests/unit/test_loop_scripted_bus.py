"""The loop against a scripted bus: each reply is read with the time of the SYNC it answers.

A responder on the host-local bus plays the drive and the encoder. On each SYNC it
samples a known motion (the cart and the stick at constant speeds) at the SYNC's time, as a
device samples at the SYNC edge, and sends each device's TPDO after a scripted delay, in
order per device, as a device on a loaded bus would. The loop runs on the host clock at
25 Hz (the script's delays are in its periods), armed, with zero gains. After every cycle
its estimate is held against the truth at the sample time the estimator gives it: the
positions within one count, the velocities within two counts over half a period (the
shortest gap the estimator differences over). The pairing does not depend on when a reply
lands, only the loop's counters do; the host's part (late cycles, skipped deadlines) is
printed on a failure.
"""

from __future__ import annotations

import heapq
import itertools
import threading
import time
import uuid
from collections.abc import Callable

import can
import numpy as np
import pytest

from rtctl.config import SupervisorParams
from rtctl.ring import Ring, RingWriter
from rtctl.runtime.loop import ControlLoop, stats_line
from rtctl.runtime.supervisor import Request, Supervisor
from rtctl.runtime.update import ActiveGains, Update
from rtctl.vocabulary import Cause, Mode
from rtctl_drivers import cia402, cia406
from rtctl_drivers.canopen_ids import SYNC_ID
from rtctl_drivers.rig import CanRig, CycleTiming, RigIds
from rtctl_drivers.units import Units

RATE_HZ = 25.0
T = 1.0 / RATE_HZ
CYCLES = 100
DRIVE_ID, ENCODER_ID, MASTER_ID = 1, 2, 127
UNITS = Units(cart_m_per_count=1e-6, cart_sign=1, cart_zero_counts=0,
              stick_rad_per_count=2 * np.pi / 10000, stick_sign=1, stick_zero_counts=0,
              rated_torque_Nm=1.0)
CART_SPEED_MPS, STICK_RATE_RADPS = 0.02, 0.01
OPERATION_ENABLED = 0x0027

# A script: (SYNC index, device) → the delays, in periods, of that device's replies to it
# (two for a duplicated frame). Per device the replies still go out in order.
Script = Callable[[int, str], tuple[float, ...]]


def every_reply(delay: float) -> Script:
    """Stretches of 10 SYNCs on time (0.1 period), then 20 late by `delay` periods."""
    return lambda i, dev: (delay if i % 30 >= 10 else 0.1,)


def bursts(i: int, dev: str) -> tuple[float, ...]:
    """Every 10th SYNC the replies to it and the next wait for the one after: three at once."""
    return (2.2,) if i % 10 == 3 else (1.2,) if i % 10 == 4 else (0.2,)


def lost_then_two(i: int, dev: str) -> tuple[float, ...]:
    """Every 7th reply of the encoder misses its cycle and lands just before the next one."""
    return (1.1,) if dev == "encoder" and i % 7 == 2 else (0.1,)


def duplicated(i: int, dev: str) -> tuple[float, ...]:
    """Every 5th reply of each device is sent twice."""
    return (0.1, 0.15) if i % 5 == 1 else (0.1,)


def truth(t: float, t0: float) -> tuple[float, float]:
    """x_c (m) and θ (rad) at plant time t (s)."""
    return CART_SPEED_MPS * (t - t0) - 0.02, STICK_RATE_RADPS * (t - t0) - 0.02


class Responder:
    """The two devices: sample the motion at each SYNC's stamp, reply as scripted."""

    def __init__(self, channel: str, script: Script, sync_time: Callable[[int], float],
                 t0: float) -> None:
        self.bus = can.Bus(interface="rtctl_local", channel=channel)
        self.script = script
        self.sync_time = sync_time  # the plant time the loop gave SYNC i
        self.t0 = t0
        self.stop = threading.Event()
        self.sent = 0
        self._queue: list[tuple[float, int, can.Message]] = []
        self._order = itertools.count()
        self._last = {"drive": 0.0, "encoder": 0.0}
        self._syncs = 0
        self.thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> Responder:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join(timeout=5)
        self.bus.shutdown()

    def _on_sync(self, stamp: float) -> None:
        i, self._syncs = self._syncs, self._syncs + 1
        xc, th = truth(self.sync_time(i), self.t0)
        frames = {
            "drive": (0x180 + DRIVE_ID, cia402.TPDO.pack(
                OPERATION_ENABLED, round(xc / UNITS.cart_m_per_count), 0)),
            "encoder": (0x180 + ENCODER_ID, cia406.TPDO.pack(
                round(th / UNITS.stick_rad_per_count) & 0xFFFFFFFF)),
        }
        for dev, (cob, data) in frames.items():
            for delay in self.script(i, dev):
                at = max(stamp + delay * T, self._last[dev])
                self._last[dev] = at
                msg = can.Message(arbitration_id=cob, data=data, is_extended_id=False)
                heapq.heappush(self._queue, (at, next(self._order), msg))

    def _run(self) -> None:
        while not self.stop.is_set():
            wait = self._queue[0][0] - time.time() if self._queue else T
            msg = self.bus.recv(timeout=max(0.0, min(wait, T)))
            if msg is not None and msg.arbitration_id == SYNC_ID:
                self._on_sync(msg.timestamp)
            while self._queue and self._queue[0][0] <= time.time():
                self.bus.send(heapq.heappop(self._queue)[2])
                self.sent += 1


def make_loop(channel: str, ring: Ring) -> ControlLoop:
    bus = can.Bus(interface="rtctl_local", channel=channel, can_filters=[
        {"can_id": 0x180 + n, "can_mask": 0x7FF, "extended": False}
        for n in (DRIVE_ID, ENCODER_ID)])
    zeros = np.zeros(4)
    params = SupervisorParams()
    rig = CanRig(bus, RigIds(DRIVE_ID, ENCODER_ID, MASTER_ID), UNITS,
                 max_lag=params.stale_cycles, plant_now=time.monotonic)
    update = Update(units=UNITS, period_s=T,
                    gains=ActiveGains.of(zeros, np.zeros((4, 4)), 0.1, 1, "zero"),
                    supervisor=Supervisor(params, T, 1.0))
    return ControlLoop(rig=rig, update=update, ring=RingWriter(ring),
                       timing=CycleTiming(RATE_HZ, heartbeat_ms=1000))


# Each script, and the loop counter it must move (so the script did what it says).
SCRIPTS = {
    "late 0.5 period": (every_reply(0.5), None),
    "late 1 period": (every_reply(1.0), None),
    "late 1.5 periods": (every_reply(1.5), "crossed"),
    "bursts of three": (bursts, "discarded"),
    "a lost reply, then two": (lost_then_two, "discarded"),
    "duplicated frames": (duplicated, "discarded"),
}


@pytest.fixture
def scripted():
    """A loop on a fresh channel of the host-local bus, and the channel; shut down after."""
    channel = f"scripted-{uuid.uuid4().hex[:8]}"
    ring = Ring.create(capacity=1 << 10)
    loop = make_loop(channel, ring)
    try:
        yield loop, channel
    finally:
        loop.rig.bus.shutdown()
        ring.close()


@pytest.mark.parametrize(("script", "counter"), SCRIPTS.values(), ids=SCRIPTS.keys())
def test_on_the_host_clock_each_reply_is_read_at_its_own_syncs_time(scripted, host_clock, script,
                                                                    counter):
    loop, channel = scripted
    t0 = time.monotonic()
    errors = []
    with Responder(channel, script, loop.rig.syncs.plant_time, t0) as responder:
        loop.t0 = time.monotonic()
        for k in range(CYCLES):
            if k == 5:
                loop.sup.request(Request.ARM, loop.slots)
            loop.cycle()
            if k < 8:
                continue  # the first differences start from nothing
            cart, stick = loop.estimator.cart, loop.estimator.stick
            xc, th = truth(cart.t, t0)[0], truth(stick.t, t0)[1]
            errors.append((k, cart.y - xc, cart.v - CART_SPEED_MPS, stick.y - th,
                           stick.v - STICK_RATE_RADPS, loop.sup.mode, loop.sup.cause))
    st = loop.stats
    host = (f"host: {st.late} late cycles, {st.skipped} skipped deadlines of {st.cycles}; "
            f"replies crossed {st.crossed}, discarded {st.discarded}, missing "
            f"{st.drive_missing}/{st.encoder_missing} (drive/encoder); {responder.sent} sent; "
            f"{host_clock.figures()}")
    e = np.array([r[1:5] for r in errors])
    worst = np.abs(e).max(axis=0)
    limits = np.array([UNITS.cart_m_per_count, 4 * UNITS.cart_m_per_count / T,
                       UNITS.stick_rad_per_count, 4 * UNITS.stick_rad_per_count / T])
    assert (worst <= limits * 1.01).all(), (
        f"worst |error| x_c {worst[0]:.2e} m, xdot_c {worst[1]:.2e} m/s, theta {worst[2]:.2e} "
        f"rad, thetadot {worst[3]:.2e} rad/s; limits {limits}; {host}")
    faults = [(r[0], r[6].name) for r in errors if r[6] != Cause.NONE]
    assert not faults and loop.sup.mode == Mode.RUNNING, f"tripped: {faults[:3]}; {host}"
    if counter is not None:
        assert getattr(st, counter) > 0, f"the script moved no {counter} counter; {host}"


def test_the_status_line_gives_the_worst_wake_up_since_the_previous_line(scripted):
    # The watchdog makes this line on the loop thread: a running maximum, not a percentile.
    loop, _ = scripted
    loop.t0 = time.monotonic()
    for _ in range(10):
        loop.cycle()
    worst = loop.stats.arrays["wake_error_us"][:loop.stats.cycles].max()
    first, second = stats_line(loop), stats_line(loop)
    assert f"wake max={worst:6.0f} us" in first, first
    assert f"wake max={0.0:6.0f} us" in second, second


def test_a_wake_up_later_than_a_period_skips_the_syncs_it_missed(scripted, monkeypatch):
    """The host holds the loop off the CPU as its sleep ends (most of a cycle is that
    sleep). Its SYNC then goes out on the newest slot, the ones it missed counted as
    skipped: sent on its own old slot, a sample taken 3.5 periods late would be read as
    on time, and the observer, which counts periods on the slots, runs off (issue 25)."""
    loop, _ = scripted
    real_sleep, sleeps, loop_thread = time.sleep, itertools.count(), threading.get_ident()

    def held_off(seconds: float) -> None:
        late = 3.5 * T if threading.get_ident() == loop_thread and next(sleeps) % 10 == 5 else 0
        real_sleep(seconds + late)

    sent: list[tuple[float, float]] = []  # (plant time sent, the slot's due time) per SYNC
    rig_sync = loop.rig.sync
    monkeypatch.setattr(loop.rig, "sync", lambda t, due: (sent.append((t, due)),
                                                          rig_sync(t, due))[-1])
    monkeypatch.setattr(time, "sleep", held_off)
    loop.t0 = time.monotonic()
    for _ in range(30):
        loop.cycle()
    lag = [t - due for t, due in sent]
    assert max(lag) < T, f"a SYNC went out {max(lag) / T:.2f} periods after its slot"
    assert loop.stats.skipped >= 3 * 3, f"skipped {loop.stats.skipped} deadlines"
