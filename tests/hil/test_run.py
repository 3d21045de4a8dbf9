"""One run on vcan0, watched from outside: the paper's x0 and platform motion for 8 s of
plant time; a good and a bad `rtctl gains install` while it balances; a Zenoh subscriber
in a third process; candump on the bus; then the daemon SIGKILLed.

8 s holds the transient (x'Px is inside tau_inv by 2 s, |x_c| peaks before 4 s) at a
fifth of the guest's time; the 20 s run of two processes on the clock is
tests/integration/test_two_processes.py's, on the host-local bus.

The run happens once (module fixture); each test asserts one thing about it.
"""

from __future__ import annotations

import itertools
import json
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from rtctl.design import gains

from ..drive_sdo import drive_word
from ..zenoh_peer import free_port, zenoh_json5
from .hilrig import (
    DRIVE_TPDO,
    EMCY_DRIVE,
    ROOT,
    RPDO,
    SLOWDOWN,
    START_GAINS,
    START_S,
    Candump,
    HilRig,
    rtctl,
)

pytestmark = pytest.mark.hil
BALANCE_S = 8.0
LISTENER = ROOT / "tests" / "integration" / "zenoh_listener.py"


@dataclass
class Installs:
    good: subprocess.CompletedProcess
    bad: subprocess.CompletedProcess
    after_good: dict[str, Any]
    after_bad: dict[str, Any]


@dataclass
class Run:
    running: dict[str, Any]
    end: dict[str, Any]
    installs: Installs | None  # None: the balance ended before its first 2 s
    heard: dict[str, Any]
    frames: list[tuple[float, int, bytes]]
    killed_at: float
    after_kill: dict[str, int] = field(default_factory=dict)
    recording: Path | None = None
    log: str = ""  # the daemon's and the simulator's last lines, for a failure's message
    guest: str = ""  # the guest's clock and load at the balance's end
    phases: str = ""  # where the fixture's wall time went


def bad_gain_file(path: Path) -> Path:
    """Well-formed and sealed, but K[0][2] = 8.0: the published certificate does not prove it."""
    doc = json.loads(START_GAINS.read_text())
    doc["K"][0][2] = 8.0
    doc["sha256"] = gains.canonical_hash(doc)
    path.write_text(json.dumps(doc))
    return path


def install_good_and_bad(rig: HilRig, work: Path) -> Installs:
    """Our synthesized K.json, then a bad file, into the running daemon."""
    # The guest's Python is ~17x slower and shares its CPUs with the rig: the verifier's
    # seconds of numpy take minutes here.
    wait = ("--timeout-s", repr(min(30.0 * SLOWDOWN, 590.0)))  # the daemon takes 600 s ahead
    good = rig.cli("gains", "install", str(work / "K.json"), *wait, timeout=40 * SLOWDOWN)
    after_good = rig.status()
    bad = rig.cli("gains", "install", str(bad_gain_file(work / "bad.json")), *wait,
                  timeout=40 * SLOWDOWN)
    return Installs(good, bad, after_good, rig.status())


class Phases:
    """Wall seconds between the marks a run makes, for its report."""

    def __init__(self) -> None:
        self.t = time.monotonic()
        self.marks: list[str] = []

    def __call__(self, what: str) -> None:
        now = time.monotonic()
        self.marks.append(f"{what} +{now - self.t:.0f} s")
        self.t = now

    def __str__(self) -> str:
        return ", ".join(self.marks)


@pytest.fixture(scope="module")
def run(tmp_path_factory, host_clock) -> Run:
    work = tmp_path_factory.mktemp("run")
    took = Phases()
    port = free_port()
    dump = Candump(work / "candump.log")
    # The good file comes from our own synthesis (its default estimator, the observer),
    # made while the rig starts up.
    synth = subprocess.Popen(rtctl("gains", "synth", "-o", str(work / "K.json")), cwd=ROOT,
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    rig = HilRig(work, telemetry=zenoh_json5(port), clock=host_clock)
    listener = subprocess.Popen([sys.executable, str(LISTENER), f"tcp/127.0.0.1:{port}",
                                 "sim", "3600", str(work / "heard.json")],
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert listener.stdout.readline().strip() == "ready"
        took("rig started")
        synth_out, _ = synth.communicate(timeout=START_S)
        assert synth.returncode == 0, synth_out
        took("gains synth done")
        time.sleep(2.0)  # the subscription reaches the rig's Zenoh peer
        # Once, from the paper's x0. The guest's timing can spoil it (a stall of the whole
        # guest trips OVERRUN or ENCODER_STALE): the tests then fail with its figures.
        armed = rig.command("arm")
        assert armed["ok"], f"arm refused: {armed.get('error')}; {rig.figures()}\n{rig.tail()}"
        running = rig.wait(lambda s: s["mode"] != "ARMED", 60 * SLOWDOWN, "RUNNING")
        took("armed, RUNNING")
        start = running["cycle"]
        installs = None
        if rig.wait_plant(2.0, "2 s of balancing")["mode"] == "RUNNING":
            took("2 s of plant")
            installs = install_good_and_bad(rig, work)
            took("two installs")
        end = rig.wait(lambda s: s["cycle"] - start >= BALANCE_S * 1000
                       or s["mode"] != "RUNNING",
                       BALANCE_S * SLOWDOWN * 3 + 120, f"{BALANCE_S:g} s of plant time")
        took(f"{BALANCE_S:g} s of plant")
        guest = rig.figures()
        listener.stdin.close()
        listener.wait(timeout=120)
        heard = json.loads((work / "heard.json").read_text())
        recording = next((work / "state" / "recordings").glob("*.mcap"), None)
        killed_at = time.time()
        rig.daemon.kill()  # SIGKILL: no controlled stop, nothing said to the drive
        rig.daemon.wait()
        time.sleep(max(2.0, 0.5 * SLOWDOWN))  # the drive's 20 ms (plant) deadline, and more
        after_kill = drive_word()  # asked by SDO, once the master is gone
        dump.stop()
        took("SIGKILL and the drive asked")
        yield Run(running, end, installs, heard, dump.frames(), killed_at, after_kill,
                  recording, rig.tail(40), guest, str(took))
    finally:
        listener.kill()
        if dump.proc.poll() is None:
            dump.stop()
        rig.close()


def test_on_the_guest_clock_balances_8_s_from_x0_inside_the_track_and_the_ellipsoid(run):
    """The guest's timing can end it early (OVERRUN, a stale device): the failure says so."""
    assert run.running["mode"] == "RUNNING", run.log
    assert run.end["mode"] == "RUNNING", (
        f"the balance from x0 ended in {run.end['mode']} ({run.end.get('cause')}) after "
        f"{(run.end['cycle'] - run.running['cycle']) / 1000:.1f} s of plant time; {run.guest}"
        f"\n{run.log}")
    assert run.end["cycle"] - run.running["cycle"] >= BALANCE_S * 1000
    xc = [x for x, m in zip(run.heard["x_c_m"], run.heard["mode"], strict=True)
          if m == "RUNNING"]
    assert len(xc) > 0.9 * BALANCE_S * 1000
    assert max(abs(x) for x in xc) < 0.15
    assert run.end["xPx"] <= 1.0  # x'Px <= 1: inside the certified ellipsoid
    print(f"balanced {(run.end['cycle'] - run.running['cycle']) / 1000:.1f} s of plant time "
          f"from x0 in one try, x'Px at the end {run.end['xPx']:.3f}; max |x_c| "
          f"{max(abs(x) for x in xc):.4f} m over every RUNNING cycle heard")
    lp = run.end["loop"]
    print(f"replies over the daemon's {lp['cycles']} cycles: {lp['replies_crossed']} crossed "
          f"into the next cycle, {lp['replies_discarded']} discarded, "
          f"{lp['drive_tpdo_missing']}/{lp['encoder_tpdo_missing']} missing (drive/encoder); "
          f"{lp['late']} cycles late, {lp['skipped_deadlines']} deadlines skipped; {run.guest}")
    print(f"the run's wall time: {run.phases}")


def test_a_good_gain_file_goes_in_while_running_and_a_bad_one_changes_nothing(run):
    i = run.installs
    assert i is not None, f"the balance ended before the gain files went in: {run.end}"
    assert i.good.returncode == 0, i.good.stderr
    assert "installed as version 2" in i.good.stdout
    assert i.after_good["gains_version"] == 2 and i.after_good["mode"] == "RUNNING", (
        i.after_good)
    assert i.bad.returncode == 1
    assert "refused" in i.bad.stderr and "(10) vertex" in i.bad.stderr, i.bad.stderr
    assert i.after_bad["gains_version"] == 2 and i.after_bad["mode"] == "RUNNING"
    assert run.end["gains_version"] == 2


def test_a_zenoh_subscriber_in_another_process_hears_every_cycle(run):
    seqs = run.heard["seqs"]
    assert len(seqs) > BALANCE_S * 1000
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # in order, no gaps
    assert run.heard["status"] and run.heard["status"][-1]["rig"] == "sim"
    assert [json.loads(g)["K"] for g in run.heard["gains"]]  # the queryable answers


def test_the_sync_period_as_the_bus_sees_it(run, record_property):
    syncs = [t for t, cob, _ in run.frames if cob == 0x080 and t < run.killed_at]
    gaps_ms = sorted((b - a) * 1e3 for a, b in itertools.pairwise(syncs))
    period_ms = SLOWDOWN  # 1 ms of plant time
    median = statistics.median(gaps_ms)
    p99 = gaps_ms[int(0.99 * (len(gaps_ms) - 1))]
    jitter = statistics.pstdev(gaps_ms)
    record_property("sync_period_ms", {"median": median, "p99": p99, "max": gaps_ms[-1],
                                       "stdev": jitter})
    print(f"SYNC as candump saw it: {len(syncs)} frames, period median {median:.3f} ms, "
          f"p99 {p99:.3f} ms, max {gaps_ms[-1]:.3f} ms, stdev {jitter:.3f} ms "
          f"(nominal {period_ms:g} ms = 1 ms x slowdown {SLOWDOWN:g})")
    assert len(syncs) > BALANCE_S * 1000
    assert abs(median - period_ms) < 0.1 * period_ms


def test_the_drive_answers_every_sync_and_follows_the_rpdos(run):
    window = [(t, cob) for t, cob, _ in run.frames if cob in (0x080, DRIVE_TPDO, RPDO)
              and t < run.killed_at]
    counts = {cob: sum(1 for _, c in window if c == cob) for cob in (0x080, DRIVE_TPDO, RPDO)}
    assert counts[DRIVE_TPDO] >= 0.99 * counts[0x080]
    assert counts[RPDO] >= 0.99 * counts[0x080]


def test_sigkill_the_drive_stops_the_torque_on_its_own(run):
    """No daemon, no RPDO, no SYNC: the drive's own deadline (0x1400:5, 20 ms of plant time)
    quick-stops it; it says so by EMCY, and its torque is zero."""
    assert run.end["mode"] == "RUNNING", (
        f"the run ended in {run.end['mode']} ({run.end.get('cause')}) before the kill: the "
        "drive was stopped already, and its RPDO deadline watches an enabled drive only")
    emcy = [t for t, cob, _ in run.frames if cob == EMCY_DRIVE and t > run.killed_at]
    assert emcy, "no EMCY from the drive after the daemon died"
    reaction_s = emcy[0] - run.killed_at
    print(f"drive EMCY {reaction_s * 1e3:.0f} ms of wall time after SIGKILL "
          f"(deadline 20 ms x slowdown {SLOWDOWN:g})")
    assert reaction_s < 0.02 * SLOWDOWN + 1.0
    assert run.after_kill["torque_per_mille"] == 0
    assert run.after_kill["statusword"] & 0x4F == 0x40  # SWITCH ON DISABLED


def test_sigkill_leaves_a_complete_recording(run):
    from mcap.reader import make_reader

    assert run.recording is not None
    end = time.monotonic() + 120
    summary = None
    while summary is None and time.monotonic() < end:
        with open(run.recording, "rb") as f:
            try:
                summary = make_reader(f).get_summary()
            except Exception:  # still being written: no footer yet
                summary = None
        if summary is None:
            time.sleep(1.0)
    assert summary is not None and summary.statistics is not None, run.recording
    topics = {c.topic for c in summary.channels.values()}
    assert {"/state", "/command", "/events"} <= topics
    assert summary.statistics.message_count > 2 * BALANCE_S * 1000
