"""rtctl as the rig runs it: `tools/install --sim` into a VM booted with systemd as init,
`systemctl start` of the simulated rig (vcan0 made by the installed networkd .netdev) and
of rtctl.service, the daemon armed over its socket, then `systemctl stop`: the controlled
stop, seen in the journal and in the simulated drive itself.

The VM runs slowed (RTCTL_HIL_SLOWDOWN, as the HIL suite): the config's [loop] slowdown
stretches the sim and the loop together, and a drop-in stretches the unit's own times
(watchdog, start, stop) by the same factor.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import pytest

from rtctl_drivers import cia402

from ..conftest import ROOT
from ..drive_sdo import drive_word
from ..hil.hilrig import CENTRED_X0, SLOWDOWN, for_a_slow_guest
from ..steady_loop import wait_for_steady_loop
from ..unit_security import MOST, too_exposed

pytestmark = pytest.mark.systemd
WHEELS = Path(os.environ.get("RTCTL_WHEELS", ROOT / "build" / "wheels"))
RTCTL = "/opt/rtctl/venv/bin/rtctl"
ETC = Path("/etc/rtctl")
DROPIN = Path("/etc/systemd/system/rtctl.service.d/slowdown.conf")
T = TypeVar("T")


def sh(*cmd: str, timeout: float = 600, check: bool = True, **kw) -> subprocess.CompletedProcess:
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, **kw)
    if check:
        assert r.returncode == 0, f"{' '.join(cmd)} -> {r.returncode}\n{r.stdout}\n{r.stderr}"
    return r


def prop(unit: str, name: str) -> str:
    return sh("systemctl", "show", "-p", name, "--value", unit).stdout.strip()


def journal(unit: str) -> str:
    return sh("journalctl", "-u", unit, "-b", "--no-pager", "-o", "cat").stdout


def status() -> dict:
    r = sh(RTCTL, "status", "--json", "--config", str(ETC / "sim.toml"), timeout=300,
           check=False)
    return json.loads(r.stdout) if r.returncode == 0 else {"ok": False, "error": r.stderr}


def wait_for(read: Callable[[], T], pred: Callable[[T], bool], timeout_s: float,
             what: str) -> T:
    end, last = time.monotonic() + timeout_s, None
    while time.monotonic() < end:
        last = read()
        if pred(last):
            return last
        time.sleep(2.0)
    pytest.fail(f"timed out after {timeout_s:g} s waiting for {what}: {last!r}\n"
                f"{journal('rtctl.service')[-3000:]}")


def wait_status(pred: Callable[[dict], bool], timeout_s: float, what: str) -> dict:
    return wait_for(status, lambda s: s.get("ok") and pred(s), timeout_s, what)


def slowed_config() -> None:
    """What an admin of a slowed VM writes: the loop's slowdown, the supervisor's tolerance
    of a slow VM's bursts (as tests/hil), the unit's times stretched alike; and where the
    simulated cart starts."""
    text = (ETC / "sim.toml").read_text()
    text = text.replace("[loop]\n", f"[loop]\nslowdown = {SLOWDOWN:g}\n", 1)
    # The cart at the centre: the paper's x0 is the HIL suite's balance.
    (ETC / "sim.toml").write_text(for_a_slow_guest(text, CENTRED_X0))
    DROPIN.parent.mkdir(parents=True, exist_ok=True)
    DROPIN.write_text(f"[Service]\nWatchdogSec={2 * SLOWDOWN:g}s\nTimeoutStartSec="
                      f"{max(90, 30 * SLOWDOWN):g}s\nTimeoutStopSec={10 * SLOWDOWN:g}s\n")


def own_account_files() -> None:
    """virtme-ng bind-mounts its own /etc/passwd, /etc/shadow, ... for its root login;
    systemd-sysusers replaces those files by a rename, which a mount point refuses. The
    overlay's copies of the host's files are underneath."""
    for f in ("/etc/passwd", "/etc/shadow", "/etc/group", "/etc/gshadow"):
        if sh("mountpoint", "-q", f, check=False).returncode == 0:
            sh("umount", f)


@pytest.fixture(scope="module")
def service():
    assert any(WHEELS.glob("numpy-*.whl")), (
        f"no wheelhouse in {WHEELS}: the VM has no network (tools/test builds it with "
        "`pip wheel -w build/wheels . setuptools`)")
    env = {**os.environ, "PIP_NO_INDEX": "1", "PIP_FIND_LINKS": str(WHEELS),
           "PIP_NO_CACHE_DIR": "1", "PIP_DISABLE_PIP_VERSION_CHECK": "1"}
    # Debian's python3: the rtctl user cannot run one under /root, as this test's is.
    own_account_files()
    t0 = time.monotonic()
    install = sh(str(ROOT / "tools" / "install"), "--sim", "--python", "/usr/bin/python3",
                 timeout=3600, env=env)
    install_s = time.monotonic() - t0
    slowed_config()
    sh("systemctl", "daemon-reload")
    # As tools/install says: a stopped rig gets its first gains offline (the store is the
    # service's StateDirectory; systemd hands it to the rtctl user at start).
    offline = sh(RTCTL, "gains", "install", "--offline", str(ETC / "gains" / "paper.json"),
                 "--config", str(ETC / "sim.toml"), timeout=1800)
    out = {"install": install, "install_s": install_s, "offline": offline}
    try:
        t0 = time.monotonic()
        # The router first, as on a rig: the daemon's telemetry reaches Zenoh through it.
        sh("systemctl", "start", "rtctl-router.service")
        sh("systemctl", "start", "rtctl-sim.service")
        # Blocks until READY=1: the drive and encoder configured over vcan0.
        out["start"] = sh("systemctl", "start", "rtctl.service", check=False, timeout=3600)
        out["start_s"] = time.monotonic() - t0
        out["active"] = prop("rtctl.service", "ActiveState")
        out["idle"] = wait_status(lambda s: s["mode"] in ("IDLE", "FAULT"), 60 * SLOWDOWN,
                                  "the loop to run")
        wait_for_steady_loop(status)  # arming into the start-up's late cycles overruns
        # A fault journald must file as a warning: the simulated rig frozen (SIGSTOP) past
        # the stale limit, then thawed.
        sh("systemctl", "kill", "--signal=SIGSTOP", "rtctl-sim.service")
        try:
            out["fault"] = wait_status(lambda s: s["mode"] == "FAULT", 60 * SLOWDOWN,
                                       "a fault from the frozen rig")
        finally:
            sh("systemctl", "kill", "--signal=SIGCONT", "rtctl-sim.service")
        out["warnings"] = sh("journalctl", "-u", "rtctl.service", "-b", "-p", "warning",
                             "--no-pager", "-o", "cat").stdout
        wait_for_steady_loop(status)
        if status()["mode"] == "FAULT":  # the frozen rig's, or what the slow start-up tripped
            sh(RTCTL, "reset", "--config", str(ETC / "sim.toml"), timeout=300)
        # The last ping's STATUS= may still be the frozen rig's FAULT line: the armed loop's
        # is a newer one.
        before_arm = prop("rtctl.service", "StatusText")
        sh(RTCTL, "arm", "--config", str(ETC / "sim.toml"), timeout=300)
        out["armed"] = wait_status(lambda s: s["mode"] not in ("IDLE", "ARMED"), 60 * SLOWDOWN,
                                   "RUNNING")
        # The loop's next WATCHDOG=1 brings its STATUS= line, now RUNNING (pings come every
        # WatchdogSec/2 of wall time).
        out["watchdog_status"] = wait_for(
            lambda: prop("rtctl.service", "StatusText"),
            lambda t: t != before_arm and ("RUNNING" in t or "FAULT" in t),
            3 * SLOWDOWN + 60, "a ping from the armed loop")
        out["before_stop"] = status()
        out["drive_running"] = drive_word()
        t0 = time.monotonic()
        out["stop"] = sh("systemctl", "stop", "rtctl.service", check=False,
                         timeout=60 + 20 * SLOWDOWN)
        out["stop_s"] = time.monotonic() - t0
        out["after"] = {p: prop("rtctl.service", p)
                        for p in ("ActiveState", "Result", "ExecMainStatus", "NRestarts")}
        out["journal"] = journal("rtctl.service")
        out["sim_journal"] = journal("rtctl-sim.service")
        out["router"] = {"active": prop("rtctl-router.service", "ActiveState"),
                         "journal": journal("rtctl-router.service")}
        out["drive_stopped"] = drive_word()
    except AssertionError as exc:  # the journals in the error itself: CI shows its end
        raise AssertionError(f"{exc}\n--- rtctl.service ---\n{journal('rtctl.service')[-3000:]}"
                             f"\n--- rtctl-sim.service ---\n"
                             f"{journal('rtctl-sim.service')[-1500:]}") from None
    else:
        yield out
    finally:
        sh("systemctl", "stop", "rtctl.service", "rtctl-sim.service", "rtctl-router.service",
           check=False)
        print(journal("rtctl.service")[-4000:])
        print(journal("rtctl-sim.service")[-2000:])


def test_install_puts_the_service_in_place_and_says_what_it_did(service):
    said = service["install"].stdout
    print(f"tools/install took {service['install_s']:.0f} s of wall time")
    for what in ("venv /opt/rtctl/venv", "unit /etc/systemd/system/rtctl.service",
                 "networkd /etc/systemd/network/80-rtctl-vcan0.netdev", "sysusers",
                 "udev /etc/udev/rules.d/60-rtctl-cpu-dma-latency.rules"):
        assert what in said, said
    assert sh("id", "-u", "rtctl").stdout.strip().isdigit()  # systemd-sysusers made it
    assert "installed paper-K-star" in service["offline"].stdout
    assert sh("stat", "-c", "%G %a", "/dev/cpu_dma_latency").stdout.split() == ["rtctl", "660"]
    # Verified where it is installed: its ExecStart, user and directories now exist.
    sh("systemd-analyze", "verify", "/etc/systemd/system/rtctl.service",
       "/etc/systemd/system/rtctl-sim.service")


def test_the_units_are_hardened_and_numpy_zenoh_and_real_time_still_work(service):
    """Each unit within its exposure limit (systemd-analyze security), and under that
    sandbox: the loop real time (test_the_service_comes_up_...), the router's Zenoh
    session, the daemon's telemetry through it, the simulator's numpy physics."""
    assert too_exposed(Path("/etc/systemd/system")) == {}, MOST
    assert service["router"]["active"] == "active", service["router"]["journal"][-2000:]
    assert "Zenoh reached: publishing as" in service["journal"], service["journal"][-3000:]
    assert "stick released" in service["sim_journal"], service["sim_journal"][-2000:]


def test_the_service_comes_up_active_against_the_simulator_on_vcan0(service):
    assert service["start"].returncode == 0, service["start"].stderr + service["journal"]
    assert service["active"] == "active"
    print(f"systemctl start took {service['start_s']:.0f} s of wall time")
    assert Path("/sys/class/net/vcan0").exists()  # from the installed .netdev
    s = service["idle"]
    assert s["loop"]["cycles"] > 0
    # READY=1 only once the drive and the encoder were configured: systemd's "Started"
    # comes after the daemon's own line saying so.
    j = service["journal"].splitlines()
    ready = next(i for i, line in enumerate(j) if "ready: drive node 1" in line)
    started = next(i for i, line in enumerate(j) if line.startswith("Started rtctl.service"))
    assert ready < started, "\n".join(j[:40])
    # Real time as the unit grants it to the rtctl user: SCHED_FIFO and locked memory.
    # Real time as the unit and the udev rule grant it to the rtctl user: SCHED_FIFO, locked
    # memory, cpu_dma_latency held at 0.
    assert re.search(r"loop at 1000 Hz .*SCHED_FIFO on, mlockall on, cpu_dma_latency 0",
                     service["journal"]), service["journal"][-2000:]


def test_it_runs_armed_with_the_watchdog_fed_from_the_loop(service):
    assert service["armed"]["mode"] == "RUNNING", service["armed"]
    assert service["before_stop"]["mode"] == "RUNNING", service["before_stop"]
    assert cia402.power_state(service["drive_running"]["statusword"]) == "OPERATION ENABLED"
    print(f"STATUS= with the loop's ping: {service['watchdog_status']!r}")
    # The loop's STATUS= comes with every WATCHDOG=1: it is the loop's line, not start-up's.
    assert "RUNNING" in service["watchdog_status"] and "wake max=" in service["watchdog_status"]


def test_journalctl_p_warning_shows_the_fault_and_no_info_line(service):
    warnings = service["warnings"]
    print(f"journalctl -p warning -u rtctl.service:\n{warnings[-1500:]}")
    assert re.search(r"mode \w+ -> FAULT \(", warnings), warnings[-2000:]
    journal_all = service["journal"]
    assert "ready: drive node" in journal_all  # an INFO line, there in the whole journal
    assert "ready: drive node" not in warnings and "event=info" not in warnings
    # journald stamps the lines itself: no second timestamp, no "rtctl" name in them.
    assert not re.search(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d", journal_all, re.M)


def test_the_simulator_has_its_own_tag_in_the_journal(service):
    tags = sh("journalctl", "-u", "rtctl-sim.service", "-b", "--no-pager", "-o",
              "verbose", "--output-fields=SYSLOG_IDENTIFIER").stdout
    assert "SYSLOG_IDENTIFIER=rtctl-sim" in tags and "SYSLOG_IDENTIFIER=rtctl\n" not in tags


def test_systemctl_stop_is_a_controlled_stop_and_the_drive_ends_disabled(service):
    assert service["stop"].returncode == 0, service["stop"].stderr
    after = service["after"]
    print(f"systemctl stop took {service['stop_s']:.1f} s of wall time; {after}")
    assert after["ActiveState"] == "inactive"
    assert after["Result"] == "success" and after["ExecMainStatus"] == "0"  # not killed
    assert after["NRestarts"] == "0"  # the watchdog never fired, nothing restarted it
    j = service["journal"]
    assert "event=signal signal=SIGTERM action=controlled_stop" in j
    assert re.search(r"loop stopped after \d+ cycles in IDLE", j), j[-2000:]
    # The controlled stop's shutdown, as the drive logged it: power stage off, no quick stop.
    assert "CiA 402 OPERATION ENABLED -> READY TO SWITCH ON (shutdown)" in \
        service["sim_journal"], service["sim_journal"][-2000:]
    # Asked afterwards: no torque, power stage still off. Once the master has been silent
    # for its heartbeat time (300 ms of plant time, 6 s of wall time here; one CI run's stop
    # took 11 s) the drive's own reaction takes it on to SWITCH ON DISABLED.
    d = service["drive_stopped"]
    assert d["torque_per_mille"] == 0
    assert cia402.power_state(d["statusword"]) in ("READY TO SWITCH ON", "SWITCH ON DISABLED"
                                                   ), hex(d["statusword"])


def test_uninstall_takes_it_away_again(service):
    sh("systemctl", "stop", "rtctl.service", "rtctl-sim.service")
    r = sh(str(ROOT / "tools" / "install"), "--uninstall")
    assert "removed /etc/systemd/system/rtctl.service" in r.stdout
    assert not Path("/opt/rtctl").exists()
    assert prop("rtctl.service", "LoadState") == "not-found"
