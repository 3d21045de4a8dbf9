"""`rtctl run` as a process: signals, logging and the daemon's lifetime."""

from __future__ import annotations

import argparse
import logging
import signal
import threading

from rtctl.config import load_config
from rtctl.daemon import Daemon

log = logging.getLogger("rtctl")


def run_daemon(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s rtctl %(message)s")
    logging.getLogger("canopen").setLevel(logging.WARNING)
    cfg = load_config(args.config)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, _frame: (log.info(
            "%s: controlled stop", signal.Signals(signum).name), stop.set()))
    daemon = Daemon(cfg, config_path=args.config, gains_file=args.gains,
                    lockstep=args.lockstep, state_dir=args.state_dir,
                    control_socket=args.socket, realtime=not args.no_realtime)
    try:
        daemon.start()
        if args.arm:
            threading.Thread(target=lambda: log.info(
                "arm: %s", daemon.loop.request("arm", timeout=10)), daemon=True).start()
        daemon.run(stop)
    finally:
        daemon.close()
    return 0
