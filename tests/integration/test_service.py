"""The systemd service: units verified as installed, and what the daemon tells systemd."""

from __future__ import annotations

import itertools
import os
import shutil
import signal
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from rtctl.vocabulary import Mode

from ..conftest import PAPER_GAINS, ROOT
from ..notify_socket import NotifySocket
from ..unit_security import MOST, exposure, too_exposed

needs_analyze = pytest.mark.skipif(shutil.which("systemd-analyze") is None,
                                   reason="systemd-analyze not installed")


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    root = tmp_path_factory.mktemp("root")
    r = subprocess.run([str(ROOT / "tools" / "install"), "--root", str(root), "--no-deps",
                        "--sim"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    return root, r.stdout


@needs_analyze
def test_systemd_analyze_verifies_every_installed_unit(installed):
    root, out = installed
    units = sorted((root / "etc/systemd/system").glob("*.service"))
    assert [u.name for u in units] == ["rtctl-router.service", "rtctl-sim.service", "rtctl.service"]
    r = subprocess.run(["systemd-analyze", "verify", *map(str, units)], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    text = (root / "etc/systemd/system/rtctl.service").read_text()
    exe, conf = f"{root}/opt/rtctl/venv/bin/rtctl", f"{root}/etc/rtctl/sim.toml"
    assert f"ExecStart={exe} run --config {conf}" in text
    assert "unit " in out and "sysusers" in out  # it says what it did


@needs_analyze
def test_each_installed_unit_is_no_more_exposed_than_its_limit(installed, tmp_path):
    root, _ = installed
    assert too_exposed(root / "etc/systemd/system") == {}, MOST
    # The score sees the hardening: without its system-call filter the daemon's is over.
    text = (root / "etc/systemd/system/rtctl.service").read_text()
    bare = tmp_path / "rtctl.service"
    bare.write_text("\n".join(line for line in text.splitlines()
                              if not line.startswith(("SystemCallFilter", "ProtectProc",
                                                      "MemoryDenyWriteExecute"))))
    assert exposure(bare) > MOST["rtctl.service"]


def test_the_daemon_waits_for_its_can_interface(installed, tmp_path):
    """BindsTo and After the interface's device: vcan0 for --sim, can0 for a rig."""
    root, _ = installed
    rig = tmp_path / "rig"
    r = subprocess.run([str(ROOT / "tools" / "install"), "--root", str(rig), "--no-deps"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    for where, iface in ((root, "vcan0"), (rig, "can0")):
        lines = (where / "etc/systemd/system/rtctl.service").read_text().splitlines()
        device = f"sys-subsystem-net-devices-{iface}.device"
        assert f"BindsTo={device}" in lines and f"After={device}" in lines, (where, lines[:12])


@needs_analyze
def test_systemd_analyze_catches_a_broken_unit(installed, tmp_path):
    root, _ = installed
    text = (root / "etc/systemd/system/rtctl.service").read_text()
    broken = tmp_path / "rtctl.service"
    broken.write_text(text.replace("Type=notify", "Type=notifyy"))
    r = subprocess.run(["systemd-analyze", "verify", str(broken)], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode != 0 or "notifyy" in r.stderr


def test_install_puts_everything_in_place_and_uninstall_removes_it(tmp_path):
    root = tmp_path / "r"
    inst = [str(ROOT / "tools" / "install"), "--root", str(root), "--no-deps"]
    assert subprocess.run(inst, capture_output=True, timeout=300).returncode == 0
    for rel in ("opt/rtctl/venv/bin/rtctl", "etc/rtctl/rig.toml", "etc/rtctl/gains/paper.json",
                "etc/systemd/network/80-rtctl-can0.network", "usr/lib/sysusers.d/rtctl.conf",
                "etc/udev/rules.d/60-rtctl-cpu-dma-latency.rules"):
        assert (root / rel).exists(), rel
    r = subprocess.run([str(root / "opt/rtctl/venv/bin/rtctl"), "gains", "verify",
                        str(root / "etc/rtctl/gains/paper.json"), "--no-margin"],
                       capture_output=True, text=True, cwd="/", timeout=120)
    assert r.returncode == 0 and "VERIFIED" in r.stdout  # the installed copy works alone
    r = subprocess.run([*inst, "--uninstall"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0
    assert not (root / "opt/rtctl").exists()
    assert not (root / "etc/systemd/system/rtctl.service").exists()
    assert (root / "etc/rtctl/rig.toml").exists()  # configs are the user's: kept


@pytest.mark.realtime
def test_ready_watchdog_stopping_and_a_safe_drive(tmp_path):
    config = tmp_path / "sim.toml"
    config.write_text((ROOT / "configs/sim.toml").read_text()
                      .replace('zenoh_config = "zenoh-loopback.json5"', "enabled = false"))
    notify = NotifySocket(tmp_path / "notify.sock")
    env = {**os.environ, "NOTIFY_SOCKET": str(notify.path), "WATCHDOG_USEC": "400000"}
    proc = subprocess.Popen([sys.executable, "-m", "rtctl.apps.cli", "run", "--config", str(config),
                             "--embedded-sim", "--gains", str(PAPER_GAINS), "--state-dir",
                             str(tmp_path / "state"), "--socket", str(tmp_path / "c.sock"),
                             "--arm"], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        end = time.monotonic() + 30
        while not notify.with_("READY=1") and time.monotonic() < end:
            time.sleep(0.05)
        time.sleep(2.5)
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=30)
    finally:
        proc.kill()
        notify.close()
    assert proc.returncode == 0, out
    ready = notify.with_("READY=1")
    assert len(ready) == 1 and "STATUS=configured" in ready[0][1]
    pings = [t for t, _ in notify.with_("WATCHDOG=1")]
    assert pings and pings[0] >= ready[0][0] - 0.5
    gaps = [b - a for a, b in itertools.pairwise(pings)]
    assert len(gaps) >= 5 and statistics.median(gaps) == pytest.approx(0.2, abs=0.08)
    assert any("STATUS=t=" in m for _, m in notify.with_("WATCHDOG=1"))
    stopping = notify.with_("STOPPING=1")
    assert stopping and stopping[0][0] > ready[0][0]
    assert "event=signal signal=SIGTERM action=controlled_stop" in out
    # The simulated drive afterwards: no torque, power stage off.
    assert "torque_Nm=0.000" in out
    assert ("drive='READY TO SWITCH ON'" in out or "drive='SWITCH ON DISABLED'" in out)


def test_the_start_up_log_gives_the_defaults_in_effect_once(tmp_path):
    """Not the [paths] that --state-dir and --socket replace, nor the [estimator] the gain
    file's observer stands in for; and not again from the telemetry process (issue 28)."""
    config = tmp_path / "sim.toml"
    config.write_text((ROOT / "configs/sim.toml").read_text()
                      .replace('zenoh_config = "zenoh-loopback.json5"', 'zenoh_config = ""'))
    state = tmp_path / "state"
    proc = subprocess.Popen([sys.executable, "-m", "rtctl.apps.cli", "run", "--config", str(config),
                             "--embedded-sim", "--lockstep", "--gains",
                             str(ROOT / "configs/gains/paper-observer.json"), "--state-dir",
                             str(state), "--socket", str(tmp_path / "c.sock")],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    try:
        # Ready comes after the recording's line, which comes once the telemetry process has
        # read its config: everything the test reads is out by then.
        for line in proc.stdout:
            lines.append(line)
            if "event=info: ready:" in line:
                break
        proc.send_signal(signal.SIGTERM)
        lines += proc.communicate(timeout=30)[0].splitlines()
    finally:
        proc.kill()
    out = "".join(lines)
    defaults = [line for line in lines if "defaults used for" in line]
    assert len(defaults) == 1, out
    assert "[plant] track_half_length_m = 0.15 m" in defaults[0]  # left out, in effect
    for replaced in ("[paths] state_dir", "[paths] control_socket", "[estimator]",
                     "[bus] interface"):
        assert replaced not in defaults[0], replaced
    ready = next(line for line in lines if "event=info: ready:" in line)
    assert ready.rstrip().endswith(f"state dir {state}"), ready
    assert "with the observer estimator (the gain file's)" in ready, ready


@pytest.mark.realtime
def test_a_killed_daemon_leaves_a_complete_recording(tmp_path):
    """SIGKILL: no controlled stop, no goodbye. The telemetry process notices it is
    orphaned, drains the ring, writes the MCAP footer and summary, and exits."""
    from mcap.reader import make_reader

    config = tmp_path / "sim.toml"
    config.write_text((ROOT / "configs/sim.toml").read_text()
                      .replace('zenoh_config = "zenoh-loopback.json5"', 'zenoh_config = ""'))
    state = tmp_path / "state"
    proc = subprocess.Popen([sys.executable, "-m", "rtctl.apps.cli", "run", "--config", str(config),
                             "--embedded-sim", "--gains", str(PAPER_GAINS), "--state-dir",
                             str(state), "--socket", str(tmp_path / "c.sock"), "--arm"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        for line in proc.stdout:
            if "event=arm reply=" in line:
                break
        time.sleep(1.0)
        proc.kill()
        proc.wait(timeout=10)
    finally:
        proc.kill()
    recording = next((state / "recordings").glob("*.mcap"))

    def cmdline(f: Path) -> str:
        try:
            return f.read_text(errors="replace")
        except OSError:  # that process has just exited
            return ""

    def telemetry_alive() -> bool:
        return any(str(state) in cmdline(f) for f in Path("/proc").glob("[0-9]*/cmdline"))

    end = time.monotonic() + 30
    while telemetry_alive() and time.monotonic() < end:
        time.sleep(0.2)
    assert not telemetry_alive(), "the telemetry process outlived its daemon"
    with open(recording, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count > 1000  # about a second at 1 kHz and more


@pytest.mark.realtime
def test_a_watchdog_ping_due_in_a_late_cycle_goes_out_in_the_next_cycle_on_time(rig_factory):
    """A late cycle where a ping falls due delays it by cycles, not by an interval: missed
    twice in a row, an interval is WatchdogSec and systemd kills a healthy daemon."""
    every = 50
    rig = rig_factory(lockstep=False)
    pings: list[int] = []
    rig.loop.watchdog = lambda lp: pings.append(lp.k)
    rig.loop.watchdog_every = every
    write = rig.loop.rig.write

    def late_when_due(*args, **kw) -> None:  # the cycles around each due ping overrun
        due = (pings[-1] if pings else -1) + every
        if due - 1 <= rig.loop.k <= due + 2:
            time.sleep(3e-3)
        write(*args, **kw)

    rig.loop.rig.write = late_when_due
    rig.run_async()
    time.sleep(1.5)
    rig.loop.rig.write = write
    gaps = [b - a for a, b in itertools.pairwise(pings)]
    st = rig.loop.stats
    # Waiting for the interval after a late due cycle: every gap 2 * every or more. Back on
    # time: every + the 4 stalled cycles + the 10 on time, and a host's hiccup now and then.
    assert len(gaps) >= 10 and statistics.median(gaps) < 1.5 * every, (
        f"cycles between pings {gaps} (every {every}, each due one late by design); the "
        f"host: {st.late} late cycles of {st.cycles}, {st.skipped} deadlines skipped")


@pytest.mark.realtime
def test_watchdog_pings_stop_while_the_loop_is_stalled(rig_factory):
    rig = rig_factory(lockstep=False)
    pings: list[float] = []
    rig.loop.watchdog = lambda _lp: pings.append(time.monotonic())
    rig.loop.watchdog_every = 50  # every 50 ms at 1 kHz
    rig.run_async()
    time.sleep(1.0)
    st = rig.loop.stats
    assert len(pings) >= 5, (  # ~19 on a quiet host: every 50 cycles on time
        f"{len(pings)} pings in a healthy second; the host: {st.late} late cycles of "
        f"{st.cycles}, {st.skipped} deadlines skipped")

    def hog() -> None:  # holds the GIL: the loop cannot meet its deadlines
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            pass

    # Python's default interval: the hog keeps the GIL 5 ms at a time (the rig on the clock
    # hands it over every 0.2 ms, as `rtctl run` does, and the loop would keep up).
    sys.setswitchinterval(5e-3)
    t0 = time.monotonic()
    t = threading.Thread(target=hog)
    t.start()
    t.join()
    during = [p for p in pings if t0 + 0.1 < p < t0 + 0.9]
    assert len(during) <= 2  # healthy: ~16 pings in that window
    assert rig.loop.sup.mode in (Mode.IDLE, Mode.FAULT)
