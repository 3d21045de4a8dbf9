"""`rtctl run` as a process: signals, systemd notification, logging, the daemon's lifetime.

systemd hears READY=1 once the drive and encoder are configured and the loop is built,
WATCHDOG=1 (with STATUS=) from the loop itself while it meets its deadlines and the control
server's thread is awake (a daemon that cannot hear `stop` is restarted, not kept), and
STOPPING=1 when SIGTERM starts the controlled stop.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
from collections.abc import Callable

from rtctl.config import load_config, with_slowdown
from rtctl.journal import setup_logging
from rtctl.runtime.commands import CommandName
from rtctl.runtime.control import SELECT_TIMEOUT_S
from rtctl.runtime.daemon import Daemon
from rtctl.runtime.loop import ControlLoop, stats_line
from rtctl.runtime.notify import Notifier

log = logging.getLogger("rtctl")
# Any other thread (the control server's, a request's) hands the GIL back to the loop within
# this; Python's default, 5 ms, is five cycles at 1 kHz: an overrun.
GIL_SWITCH_INTERVAL_S = 2e-4
# The control server wakes at least every SELECT_TIMEOUT_S; older than this, it is dead.
COMMAND_PATH_MAX_AGE_S = 4 * SELECT_TIMEOUT_S


def watchdog_every_cycles(rate_hz: float) -> int:
    """Ping at half of WATCHDOG_USEC (systemd's advice); 0 when systemd asks for none."""
    usec = os.environ.get("WATCHDOG_USEC")
    pid = os.environ.get("WATCHDOG_PID")
    if not usec or (pid and int(pid) != os.getpid()):
        return 0
    return max(1, round(int(usec) / 2e6 * rate_hz))


def watchdog_ping(notifier: Notifier, daemon: Daemon
                  ) -> Callable[[ControlLoop], None]:
    """The loop's watchdog callback: WATCHDOG=1 only while the command path is alive too."""
    max_age_s = COMMAND_PATH_MAX_AGE_S * daemon.cfg.loop.slowdown  # a slowed VM, slowed
    silent = threading.Event()

    def ping(lp: ControlLoop) -> None:
        server = daemon.server
        if server is None or not server.alive(max_age_s):
            if not silent.is_set():
                silent.set()
                log.critical("event=watchdog action=silent reason=control_server_dead")
            return
        notifier.notify(f"WATCHDOG=1\nSTATUS={stats_line(lp)}")
    return ping


def run_daemon(args: argparse.Namespace) -> int:
    setup_logging("rtctl")
    logging.getLogger("canopen").setLevel(logging.WARNING)
    cfg = with_slowdown(load_config(args.config), args.slowdown)
    notifier = Notifier()
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        notifier.notify("STOPPING=1")
        log.info("event=signal signal=%s action=controlled_stop", signal.Signals(signum).name)
        stop.set()

    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)
    sim = None
    if args.embedded_sim:
        # The simulated rig in this process, on a host-local bus: no rig, no vcan needed.
        from rtctl.sim.simulator import Simulator, on_local_bus
        cfg, bus = on_local_bus(cfg, "rtctl-embedded")
        # One clock for both: a lockstep loop with a wall-clock simulator sees the devices'
        # heartbeats (100 ms of wall time) as many loop periods old: HEARTBEAT_LOST.
        sim = Simulator(cfg, bus,
                        lockstep=args.lockstep, tick_s=0.01,
                        slowdown=cfg.loop.slowdown).start()
    daemon = Daemon(cfg, config_path=args.config, gains_file=args.gains,
                    lockstep=args.lockstep, state_dir=args.state_dir,
                    control_socket=args.socket, realtime=not args.no_realtime)
    try:
        daemon.start()
        loop = daemon.loop
        assert loop is not None
        every = watchdog_every_cycles(cfg.control.rate_hz / cfg.loop.slowdown)
        if every:
            loop.watchdog, loop.watchdog_every = watchdog_ping(notifier, daemon), every
        notifier.notify(f"READY=1\nSTATUS=configured; gains {loop.gains.id}")
        if args.arm:
            def arm() -> None:  # once the loop runs: real-time set-up can take seconds
                loop.started.wait()
                log.info("event=arm reply=%s", loop.request(CommandName.ARM, timeout=10))
            threading.Thread(target=arm, daemon=True).start()
        daemon.run(stop, whole_process=True)
    finally:
        daemon.close()
        if sim is not None:
            log.info("event=sim_exit drive=%r torque_Nm=%.3f", str(sim.drive.power),
                     sim.drive.torque_Nm())
            sim.stop()
    return 0
