"""Each interlock, tripped on vcan0 through the running simulator's fault injection and
seen from outside: the daemon's status, the controlword candump saw go to the drive, and
the torque the drive itself reported afterwards.

One rig for all of them, the cart starting at the centre: after each trip the simulator's
`catch` puts the stick back, the operator's reset and arm follow, and the next fault goes
in. Not here (lockstep integration tests cover them): the hard track limit (the soft
limit trips first by design), leaving the certified set and the overrun streak (no fault
of the plant makes them).
"""

from __future__ import annotations

import struct
import time
from dataclasses import dataclass

import pytest

from drivers import cia402

from .hilrig import CENTRED_X0, DRIVE_TPDO, RPDO, SLOWDOWN, Candump, HilRig, stalled

pytestmark = pytest.mark.hil


@dataclass(frozen=True)
class Trip:
    name: str
    step: str
    cause: str
    controlword: int
    undo: str = ""  # a step that puts the reading back once the fault has tripped
    before_arm: bool = False  # the step sets the scene; arming trips it


TRIPS = [
    Trip("encoder stale", "drop:node=encoder,count=20", "ENCODER_STALE",
         cia402.CW_QUICK_STOP),
    Trip("encoder implausible", "jump:node=encoder,counts=500", "ENCODER_IMPLAUSIBLE",
         cia402.CW_QUICK_STOP, undo="jump:node=encoder,counts=-500"),
    # Put back tilted, outside any capture: armed, it falls past 0.35 rad. (A reading
    # that tilts by itself makes the controller chase it into the soft track limit first.)
    Trip("stick angle", "catch:theta_rad=0.3", "STICK_ANGLE", cia402.CW_DISABLE_VOLTAGE,
         before_arm=True),
    Trip("drive fault", "drive_fault:code=0x2310,duration_s=0.05", "DRIVE_FAULT",
         cia402.CW_DISABLE_VOLTAGE),
    Trip("drive heartbeat lost", "drive_silent:frames=heartbeat,duration_s=0.6",
         "HEARTBEAT_LOST", cia402.CW_DISABLE_VOLTAGE),
    Trip("EMCY", "emcy:code=0x4210", "EMCY", cia402.CW_QUICK_STOP),
    Trip("soft track limit", "jump:node=drive,counts=-30000,over_s=0.03", "SOFT_TRACK",
         cia402.CW_QUICK_STOP, undo="jump:node=drive,counts=30000,over_s=0.03"),
]
TRIES = 3


@dataclass
class Tripped:
    trip: Trip
    injected_at: float  # wall clock, as candump stamps frames
    status: dict
    until: float = 0.0
    stalls: int = 0  # tries the guest's stalls spoiled (an OVERRUN trip instead)


def arm(rig: HilRig, balance: bool) -> None:
    if not balance:
        assert rig.command("arm")["ok"]
        return
    # What is tested here is the reaction to the injected fault; a balance that a stalled
    # guest spoils before the fault goes in is set up again (test_run tests the balance).
    for _ in range(TRIES):
        assert rig.command("arm")["ok"]
        rig.wait(lambda s: s["mode"] != "ARMED", 30 + 2 * SLOWDOWN, "RUNNING again")
        if rig.wait_plant(0.5, "half a second of balancing")["mode"] == "RUNNING":
            return
        rig.put_back()
    pytest.fail(f"no half second of balancing in {TRIES} tries\n{rig.tail()}")


def trip_once(rig: HilRig, trip: Trip) -> Tripped:
    rig.put_back()
    if trip.before_arm:
        rig.put_back(trip.step)
        at = time.time()
        arm(rig, balance=False)
    else:
        arm(rig, balance=True)
        at = time.time()
        rig.inject(trip.step)
    status = rig.wait(lambda s: s["mode"] == "FAULT", 30 + 2 * SLOWDOWN, f"{trip.name} to trip")
    time.sleep(0.3 * SLOWDOWN)  # the drive's reaction, on the bus
    if trip.undo:
        rig.inject(trip.undo)
    return Tripped(trip, at, status, until=time.time())


@pytest.fixture(scope="module")
def tripped(tmp_path_factory):
    work = tmp_path_factory.mktemp("interlocks")
    dump = Candump(work / "candump.log")
    rig = HilRig(work, telemetry=None, x0=CENTRED_X0)
    try:
        out = []
        for trip in TRIPS:
            # A stall of the guest that trips the overrun streak first is the machine, not
            # the fault under test: that try is done again (and counted).
            for stalls in range(TRIES):
                t = trip_once(rig, trip)
                t.stalls = stalls
                if not stalled(t.status):
                    break
            out.append(t)
        dump.stop()
        frames = dump.frames()
        yield {t.trip.name: (t, [f for f in frames if t.injected_at <= f[0] < t.until])
               for t in out}
    finally:
        if dump.proc.poll() is None:
            dump.stop()
        rig.close()


@pytest.mark.parametrize("name", [t.name for t in TRIPS])
def test_interlock_trips_and_the_drive_stops(tripped, name):
    t, frames = tripped[name]
    if t.stalls:
        print(f"{name}: {t.stalls} tr{'y' if t.stalls == 1 else 'ies'} before this one ended "
              "on OVERRUN (the guest stalled); done again")
    assert t.status["cause"] == t.trip.cause, t.status
    seen = {hex(c): sum(1 for _, cob, _ in frames if cob == c) for c in {f[1] for f in frames}}
    # The first RPDO that is none of arming's (shutdown, switch on, enable) is the reaction.
    rpdos = [struct.unpack("<Hh", d) for _, cob, d in frames if cob == RPDO]
    arming = (cia402.CW_SHUTDOWN, cia402.CW_SWITCH_ON, cia402.CW_ENABLE)
    reaction = next(((cw, tq) for cw, tq in rpdos if cw not in arming), None)
    assert reaction == (t.trip.controlword, 0), f"{reaction}; frames by COB-ID: {seen}"
    # And the drive says so itself: its last TPDOs report zero torque, power stage off or
    # quick-stopping.
    tpdos = [struct.unpack("<Hih", d) for _, cob, d in frames if cob == DRIVE_TPDO]
    assert tpdos, "no TPDO from the drive after the fault"
    sw, _, torque = tpdos[-1]
    assert torque == 0
    assert cia402.power_state(sw) in ("SWITCH ON DISABLED", "QUICK STOP ACTIVE", "FAULT",
                                      "READY TO SWITCH ON"), hex(sw)
