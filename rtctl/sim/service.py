"""`rtctl sim`: the simulated rig as a process of its own, until SIGINT/SIGTERM."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import signal
import sys
import threading

from rtctl.config import ConfigError, configs_dir, defaults_line, load_config, with_slowdown
from rtctl.journal import setup_logging
from rtctl.sim.faults import load_scenario, parse_step
from rtctl.sim.simulator import Simulator
from rtctl_drivers.bus import open_bus

SIM_CONFIG = configs_dir() / "sim.toml"
log = logging.getLogger("rtctl.sim")


def run_simulator(args: argparse.Namespace) -> int:
    setup_logging("rtctl-sim")
    logging.getLogger("canopen").setLevel(logging.WARNING)  # one line per SDO otherwise
    # The config's slowdown is the loop's too: one setting keeps sim and daemon together.
    cfg = with_slowdown(load_config(args.config or SIM_CONFIG), args.slowdown)
    steps = load_scenario(args.scenario) if args.scenario else []
    steps += [parse_step(s) for s in args.fault]
    interface = args.interface or cfg.bus.interface
    channel = args.channel or cfg.bus.channel
    cfg = dataclasses.replace(cfg, bus=dataclasses.replace(cfg.bus, interface=interface,
                                                           channel=channel))
    if line := defaults_line(cfg):
        log.info("%s", line)
    bus = open_bus(cfg.bus.interface, cfg.bus.channel)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    # The devices' timers every 2 ms (each SYNC also runs them): a 1 ms tick thread took
    # the GIL from the frames' thread a thousand times a second, for deadlines of 20 ms.
    sim = Simulator(cfg, bus, lockstep=args.lockstep, rate_hz=args.rate, scenario=steps,
                    slowdown=cfg.loop.slowdown, tick_s=0.002)
    mode = "lockstep" if args.lockstep else f"real time, slowdown {cfg.loop.slowdown:g}"
    log.info("simulating rig '%s' on %s %s (%s, %d fault step(s)); drive node %d, "
             "encoder node %d", cfg.rig.name, interface, channel, mode, len(steps),
             cfg.bus.drive_node_id, cfg.bus.encoder_node_id)
    with sim:
        if args.faults_from_stdin:
            threading.Thread(target=_steps_from_stdin, args=(sim,), daemon=True).start()
        while not stop.wait(0.05):
            if args.seconds is not None and sim.now() >= args.seconds:
                break
        with sim.lock:
            t, x, syncs = sim.now(), sim.physics.x.copy(), sim.sync_count
    held = "" if args.lockstep else (
        f"; the plant stood still {sim.clock.lost_s / sim.clock.slowdown:.3f} s of plant time "
        f"over {sim.clock.stalls} stall(s) of this process")
    log.info("stopped at t=%.3f s after %d SYNC(s): x_c=%+.4f m theta=%+.4f rad%s%s%s",
             t, syncs, x[0], x[2], " CRASHED" if sim.crashed else "",
             " FALLEN" if sim.fallen else "", held)
    return 0


def _steps_from_stdin(sim: Simulator) -> None:
    """One step per line, `FAULT[:name=value,...]` (now) or `FAULT@AT_S...`; a bad line
    is reported and ignored, the run goes on."""
    for n, line in enumerate(sys.stdin, start=1):
        text = line.strip()
        if not text:
            continue
        try:
            sim.schedule(parse_step(text, where=f"stdin line {n} {text!r}", now=True))
        except ConfigError as exc:
            log.error("%s; ignored", exc)
