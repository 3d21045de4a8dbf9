"""`stop` is heard whatever else the control socket is doing: a slow client (a byte every
3 s), 200 held-open connections and a gain install verifying, against a daemon balancing
on the clock (simulator and daemon in this process, the host-local bus; the attacking
clients in a process of their own, as they would be). Measured off the bus, as candump
would see it: the first RPDO that commands the drive to stop.

The verifier is held (SIGSTOP) from the moment it starts until stop is answered, so that
the install is still in progress whatever this host's speed (it has taken 0.4-5 s here); a
nice-10 spinning process stands in for its CPU load meanwhile."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from rtctl.ring import FLAG_LATE
from rtctl.runtime import control
from rtctl.runtime.service import GIL_SWITCH_INTERVAL_S
from rtctl.vocabulary import Mode
from rtctl_drivers import cia402

from ..conftest import PAPER_GAINS, ROOT

pytestmark = pytest.mark.realtime  # on the host's clock
STOP_BUDGET_S = 0.100
SLOW_CLIENT_EVERY_S = 3.0
SPINNER = ["nice", "-n", "10", sys.executable, "-c", "while True: pass"]


def bounded_wait(pred, timeout_s: float, what) -> None:
    """`what` is a text, or a callable for one told as it stands at the timeout."""
    end = time.monotonic() + timeout_s
    while not pred():
        assert time.monotonic() < end, \
            f"timed out after {timeout_s:g} s waiting for {what() if callable(what) else what}"
        time.sleep(0.005)


# Another process, as clients are: 200 connections that begin a request and hold it open,
# one client that sends a byte every few seconds (the old server gave each recv 10 s), and,
# on "go", `rtctl stop` as the CLI sends it, timed on this host's wall clock.
ATTACKERS = """
import json, socket, sys, threading, time
from rtctl.runtime import control
path, every_s = sys.argv[1], float(sys.argv[2])
held = []
for _ in range(200):
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.connect(path)
    s.sendall(b'{"cmd": "st')
    held.append(s)
slow = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
slow.connect(path)
def trickle():
    for byte in b'{"cmd": "status"}':
        try:
            slow.send(bytes([byte]))
        except OSError:
            return
        time.sleep(every_s)
threading.Thread(target=trickle, daemon=True).start()
print("ready", flush=True)
sys.stdin.readline()
t_asked = time.time()
reply = control.call(path, {"cmd": "stop"}, timeout=2.0)
print(json.dumps({"t_asked": t_asked, "t_answered": time.time(), "reply": reply}), flush=True)
sys.stdin.readline()
"""


def test_stop_under_load_is_answered_and_acted_on_within_100_ms_unless_the_host_stalls_the_set_up(
        rig_factory, observer):
    switch = sys.getswitchinterval()
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)  # as `rtctl run` does
    try:
        # Simulator and loop share this interpreter, so a GIL stall of the host must not
        # be an interlock here: test_realtime's drive deadline, the cart at the centre (a
        # reply that crossed into the next cycle reads as speed), and no overrun streak
        # under 1 s (this host has run 361 of 1416 cycles late with the load going in,
        # enough for a streak of 50); the plant stands still while the host stops the
        # process (`PlantClock`).
        measure_stop_under_load(rig_factory(
            gains=PAPER_GAINS, lockstep=False, x0=np.zeros(4), bus={"rpdo_timeout_ms": 100},
            supervisor={"stale_cycles": 100, "overrun_streak": 1000,
                        "waive_timing_certificate": True}), observer)
    finally:
        sys.setswitchinterval(switch)


def clear_fault(rig, during: str) -> None:
    """A fault in IDLE (the interlocks that watch timing run in every mode) that this host's
    stall tripped: said, reset once the loop is steady again, and IDLE before the arm."""
    if rig.loop.sup.mode != Mode.FAULT:
        return
    cause = rig.loop.sup.cause.name
    print(f"\n{cause} in IDLE during {during}: this host's timing; {rig.host_figures()}")
    path = rig.daemon.socket_path
    bounded_wait(lambda: control.call(path, {"cmd": "reset"}, timeout=2)["ok"], 10,
                 lambda: f"reset accepted after {cause} ({rig.host_figures()})")
    bounded_wait(lambda: rig.loop.sup.mode == Mode.IDLE, 10,
                 lambda: f"IDLE after reset (mode {rig.loop.sup.mode.name}, "
                         f"{rig.loop.sup.cause.name}): this host's timing; {rig.host_figures()}")


def measure_stop_under_load(rig, observer) -> None:
    path = rig.daemon.socket_path
    rig.run_async()
    # The first second of a new loop here is late (imports, page faults): wait it out and
    # clear what it tripped before arming.
    bounded_wait(lambda: rig.loop.k > 1000, 30, "the loop's first 1000 cycles")
    clear_fault(rig, "the loop's start")
    install: list[dict] = []
    installer = threading.Thread(target=lambda: install.append(control.call(
        path, {"cmd": "gains_install", "file": PAPER_GAINS.read_text(), "name": "load.json"},
        timeout=120)))
    attackers = subprocess.Popen([sys.executable, "-c", ATTACKERS, str(path),
                                  repr(SLOW_CLIENT_EVERY_S)], stdin=subprocess.PIPE,
                                 stdout=subprocess.PIPE, text=True, cwd=ROOT)
    verifier: subprocess.Popen[str] | None = None
    spinner: subprocess.Popen[bytes] | None = None
    try:
        # The load goes in before the arm: the attackers' Python start-up (imports, a core for
        # a second) would starve the simulated devices' threads, which share this interpreter;
        # the connections and the held install persist through stop.
        assert attackers.stdout is not None and attackers.stdin is not None
        assert attackers.stdout.readline() == "ready\n", "the attacking clients did not start"
        installer.start()
        bounded_wait(lambda: rig.daemon.installer.verifier is not None, 30,
                     "the install's verification subprocess")
        verifier = rig.daemon.installer.verifier
        assert verifier is not None, "the install's verification ended as soon as it began"
        verifier.send_signal(signal.SIGSTOP)
        spinner = subprocess.Popen(SPINNER)
        time.sleep(0.2)  # the spinner's start-up while still IDLE
        clear_fault(rig, "the load going in")
        armed = control.call(path, {"cmd": "arm"}, timeout=10)
        assert armed["ok"], f"arm refused under load: {armed}; {rig.host_figures()}"
        bounded_wait(lambda: rig.loop.sup.mode == Mode.RUNNING, 30,
                     lambda: f"RUNNING after arm (mode {rig.loop.sup.mode.name}; "
                             f"{rig.host_figures()})")
        time.sleep(0.2)  # past the capture's transient
        mode = rig.loop.sup.mode
        assert mode == Mode.RUNNING, (
            f"the loop was {mode.name} ({rig.loop.sup.cause.name}) before stop was asked: "
            f"this host stalled it while the load was set up; {rig.host_figures()}")
        k0 = rig.loop.k
        attackers.stdin.write("go\n")
        attackers.stdin.flush()
        stop = json.loads(attackers.stdout.readline())
        verifying = rig.daemon.installer.verifier is verifier
        verifier.send_signal(signal.SIGCONT)
        reply, t_asked, t_answered = stop["reply"], stop["t_asked"], stop["t_answered"]
        bounded_wait(lambda: rig.loop.sup.mode != Mode.RUNNING, 5,
                     f"the loop out of RUNNING after stop (reply {reply})")
        time.sleep(0.05)  # a few cycles past it, to see that none was lost
    finally:
        if verifier is not None and verifier.poll() is None:
            verifier.send_signal(signal.SIGCONT)
        if spinner is not None:
            spinner.kill()
            spinner.wait(timeout=10)
        attackers.kill()
        attackers.wait(timeout=10)
        installer.join(timeout=130)
    assert reply["ok"], reply
    rpdo = 0x200 + rig.cfg.bus.drive_node_id
    on_bus = [m.timestamp for m in observer() if m.arbitration_id == rpdo
              and m.timestamp >= t_asked
              and cia402.RPDO.unpack_from(m.data)[0] == cia402.CW_SHUTDOWN]
    records = rig.collect()
    after = records[records["seq"] >= k0]
    acted = after[after["controlword"] == cia402.CW_SHUTDOWN]
    assert on_bus and len(acted), (
        f"no RPDO with controlword 0x0006 (shutdown) after stop; the loop ended "
        f"{rig.loop.sup.mode.name} ({rig.loop.sup.cause.name}); {rig.host_figures()}")
    # The cycles from the request to five past the first one that commanded the stop.
    window = after[after["seq"] <= acted["seq"][0] + 5]
    late_in_window = int(np.count_nonzero(window["flags"] & FLAG_LATE))
    # A deadline skipped after a stall leaves no record: a gap between two SYNCs' times.
    skipped_in_window = int(np.count_nonzero(np.diff(window["t_s"]) > 1.5 * rig.loop.period))
    answered_s, acted_s = t_answered - t_asked, on_bus[0] - t_asked
    print(f"\nstop under load: answered {1e3 * answered_s:.1f} ms, acted on (first shutdown "
          f"RPDO on the bus, cycle {int(acted['seq'][0])}) {1e3 * acted_s:.1f} ms after it was "
          f"asked at cycle {k0}; {late_in_window} of {len(window)} cycles late and "
          f"{skipped_in_window} deadlines skipped in between; install still verifying when "
          f"answered: {verifying}; {rig.host_figures()}")
    assert verifying, "the install's verification ended while it was held: a new one began?"
    assert install and isinstance(install[0].get("ok"), bool), install
    assert answered_s <= STOP_BUDGET_S and acted_s <= STOP_BUDGET_S, (
        f"stop answered after {1e3 * answered_s:.1f} ms, acted on after {1e3 * acted_s:.1f} "
        f"ms (budget {1e3 * STOP_BUDGET_S:.0f} ms); {rig.host_figures()}")
    # Late and skipped cycles are printed, not judged: with the simulated devices in this
    # interpreter and the load's processes on 2 cores, this host loses some at any time
    # (host_figures: a few % of cycles while the load runs), stop or no stop.
    assert (np.diff(window["seq"]) == 1).all(), "a cycle is missing from the ring"
