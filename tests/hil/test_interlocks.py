"""Each interlock, tripped on vcan0 through the running simulator's fault injection and
seen from outside: the daemon's status, the controlword candump saw go to the drive, and
the torque the drive itself reported afterwards.

One rig for all of them, the cart starting at the centre: after each trip the simulator's
`catch` puts the stick back, the operator's reset and arm follow, and the next fault goes
in. Each fault goes in once, never again: where the arm or the balance before it did not
hold, that trip's test fails with the guest's figures (cyclictest, load, late cycles).

Not here: the hard track limit (the soft limit trips first by design), torque tracking
(the simulator's `derate`), the limit switches and leaving the certified set, which the
lockstep integration tests trip, and the overrun streak, which the host-clock one does
(tests/integration/test_realtime.py): no fault of the plant makes them.
"""

from __future__ import annotations

import struct
import time
from dataclasses import dataclass

import pytest

from rtctl_drivers import cia402

from .hilrig import CENTRED_X0, DRIVE_TPDO, RPDO, SLOWDOWN, Candump, HilRig

pytestmark = pytest.mark.hil


@dataclass(frozen=True)
class Trip:
    name: str
    step: str
    cause: str
    controlword: int
    undo: str = ""  # a step that puts the reading back once the fault has tripped
    before_arm: bool = False  # the step sets the scene; arming trips it
    # Other causes the same event can be read as first, each with its reaction.
    also: tuple[tuple[str, int], ...] = ()


TRIPS = [
    Trip("encoder stale", "drop:node=encoder,count=20", "ENCODER_STALE",
         cia402.CW_QUICK_STOP),
    Trip("encoder implausible", "jump:node=encoder,counts=500", "ENCODER_IMPLAUSIBLE",
         cia402.CW_QUICK_STOP, undo="jump:node=encoder,counts=-500"),
    # Put back tilted, outside any capture: armed, it falls past 0.35 rad. (A reading
    # that tilts by itself makes the controller chase it into the soft track limit first.)
    Trip("stick angle", "catch:theta_rad=0.3", "STICK_ANGLE", cia402.CW_DISABLE_VOLTAGE,
         before_arm=True),
    # A faulted drive says so twice: in its statusword (the loop's next TPDO) and by EMCY
    # (canopen's thread). Whichever the daemon reads first is the cause.
    Trip("drive fault", "drive_fault:code=0x2310,duration_s=0.05", "DRIVE_FAULT",
         cia402.CW_DISABLE_VOLTAGE, also=(("EMCY", cia402.CW_QUICK_STOP),)),
    Trip("drive heartbeat lost", "drive_silent:frames=heartbeat,duration_s=0.6",
         "HEARTBEAT_LOST", cia402.CW_DISABLE_VOLTAGE),
    Trip("EMCY", "emcy:code=0x4210", "EMCY", cia402.CW_QUICK_STOP),
    # The cart's reading slips away at 2 m/s, no torque moving it: the observer's
    # prediction and the reading part at once.
    Trip("cart encoder slip", "jump:node=drive,counts=-30000,over_s=0.03", "MODEL_MISMATCH",
         cia402.CW_QUICK_STOP, undo="jump:node=drive,counts=30000,over_s=0.03"),
    # The platform shaking 60 times harder really moves the cart (in lockstep: to the soft
    # limit's stop point 1.0 s after, the model's innovations within bounds).
    Trip("soft track limit", "platform_scale:scale=60", "SOFT_TRACK", cia402.CW_QUICK_STOP,
         undo="platform_scale:scale=1"),
]
@dataclass
class Tripped:
    trip: Trip
    injected_at: float  # wall clock, as candump stamps frames
    status: dict
    until: float = 0.0
    guest: str = ""  # the guest's clock and load when it tripped
    not_set_up: str = ""  # why the arm or the balance before the fault did not hold


def arm(rig: HilRig) -> str:
    """Arm; "" if the daemon took it, else why not."""
    if (armed := rig.command("arm"))["ok"]:
        return ""
    return f"arm refused: {armed.get('error')}; {rig.figures()}"


def balance(rig: HilRig) -> str:
    """Arm and balance half a second; "" if it held, else what ended it."""
    if refused := arm(rig):
        return refused
    rig.wait(lambda s: s["mode"] != "ARMED", 30 + 2 * SLOWDOWN, "RUNNING")
    st = rig.wait_plant(0.5, "half a second of balancing")
    if st["mode"] == "RUNNING":
        return ""
    return (f"the balance before the fault ended in {st['mode']} ({st.get('cause')}) on the "
            f"guest's clock at x^ {st.get('state')}; {rig.figures()}\n{rig.tail(30)}")


def trip_once(rig: HilRig, trip: Trip) -> Tripped:
    rig.put_back()
    if trip.before_arm:
        rig.put_back(trip.step)
        at = time.time()
        if refused := arm(rig):
            return Tripped(trip, at, rig.status(), not_set_up=refused)
    else:
        if failed := balance(rig):
            return Tripped(trip, time.time(), rig.status(), not_set_up=failed)
        at = time.time()
        rig.inject(trip.step)
    status = rig.wait(lambda s: s["mode"] == "FAULT", 30 + 2 * SLOWDOWN, f"{trip.name} to trip")
    guest = rig.figures()
    time.sleep(0.3 * SLOWDOWN)  # the drive's reaction, on the bus
    if trip.undo:
        rig.inject(trip.undo)
    return Tripped(trip, at, status, until=time.time(), guest=guest)


@pytest.fixture(scope="module")
def tripped(tmp_path_factory, host_clock):
    work = tmp_path_factory.mktemp("interlocks")
    dump = Candump(work / "candump.log")
    rig = HilRig(work, telemetry=None, x0=CENTRED_X0, clock=host_clock)
    try:
        out = [trip_once(rig, trip) for trip in TRIPS]  # each once
        dump.stop()
        frames = dump.frames()
        yield {t.trip.name: (t, [f for f in frames if t.injected_at <= f[0] < t.until])
               for t in out}
    finally:
        if dump.proc.poll() is None:
            dump.stop()
        rig.close()


@pytest.mark.parametrize("name", [t.name for t in TRIPS])
def test_on_the_guest_clock_each_interlock_trips_and_the_drive_stops(tripped, name):
    """The guest's timing can trip OVERRUN (a stall) before the fault: the failure says so."""
    t, frames = tripped[name]
    assert not t.not_set_up, t.not_set_up
    reactions = {t.trip.cause: t.trip.controlword, **dict(t.trip.also)}
    cause = t.status.get("cause")
    assert cause in reactions, (
        f"{cause} tripped, not {' or '.join(reactions)}: {t.status}; {t.guest}")
    seen = {hex(c): sum(1 for _, cob, _ in frames if cob == c) for c in {f[1] for f in frames}}
    # The first RPDO that is none of arming's (shutdown, switch on, enable) is the reaction.
    rpdos = [struct.unpack("<Hh", d) for _, cob, d in frames if cob == RPDO]
    arming = (cia402.CW_SHUTDOWN, cia402.CW_SWITCH_ON, cia402.CW_ENABLE)
    reaction = next(((cw, tq) for cw, tq in rpdos if cw not in arming), None)
    assert reaction == (reactions[cause], 0), f"{reaction}; frames by COB-ID: {seen}"
    # And the drive says so itself: its last TPDOs report zero torque, power stage off or
    # quick-stopping.
    tpdos = [struct.unpack("<Hih", d) for _, cob, d in frames if cob == DRIVE_TPDO]
    assert tpdos, "no TPDO from the drive after the fault"
    sw, _, torque = tpdos[-1]
    assert torque == 0
    assert cia402.power_state(sw) in ("SWITCH ON DISABLED", "QUICK STOP ACTIVE", "FAULT",
                                      "READY TO SWITCH ON"), hex(sw)
