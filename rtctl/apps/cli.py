"""`rtctl …`: the parser of every sub-command and the entry point. What each one does is
its handler's (`rtctl/apps/handlers.py`); argument types and the options commands share
are `rtctl/apps/py`'s. An error a user can fix is one line and its exit status;
anything else is a bug, with its traceback and status 70.
"""

from __future__ import annotations

import argparse
import signal
import sys
import traceback
from pathlib import Path

from rtctl import __version__
from rtctl.apps import handlers
from rtctl.apps.arguments import (
    add_config,
    add_embedded_sim,
    add_estimator,
    add_lockstep,
    add_slowdown,
    add_socket,
    add_state_dir,
    add_zenoh_client,
    install_timeout,
    port,
    positive,
    positive_int,
    rig_name,
    timing_fault,
    weights,
)
from rtctl.errors import USER_ERRORS, ExitStatus, describe_exit_statuses, exit_status_of
from rtctl.runtime.commands import CommandName
from rtctl.sim.faults import Fault
from rtctl.telemetry.keyspace import ROUTER_ENDPOINT
from rtctl.telemetry.watch import FORGET_AFTER_S, MAX_RIGS


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rtctl",
        description="Real-time control of an inverted pendulum on a Stewart platform "
                    "(Hsu & Fong 2002): the control daemon and its control socket, a simulated "
                    "rig, LMI gain design and certification, telemetry and recordings. "
                    "Start with `rtctl demo`.",
        epilog=describe_exit_statuses(), formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"rtctl {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    g = sub.add_parser("gains", help="design, verify and manage state-feedback gains (K.json)")
    gsub = g.add_subparsers(dest="gains_command", required=True, metavar="ACTION")

    s = gsub.add_parser(
        "synth", help="design a gain with the paper's LMIs (problem 33) and certify it",
        description="Solve problem (33) (or (15) with --free-disturbance) with cvxpy + Clarabel, "
                    "re-check the result with numpy, and write a K.json only if it is certified.",
    )
    add_config(s)
    s.add_argument("-o", "--output", type=Path, required=True, metavar="K.json")
    s.add_argument("--weights", type=weights, metavar="W_TAU,W_Y",
                   help="objective weights of tau_inv and ||Y|| (default from config: 50,1)")
    s.add_argument("--gamma0", type=positive("m"),
                   help="bound on the ultimate set's major semi-axis, m")
    s.add_argument("--free-disturbance", action="store_true",
                   help="problem (15): the disturbance bounds become decision variables")
    s.add_argument("--torque-limit", type=positive("N*m"), metavar="N_M",
                   help="also require |Kx| <= N_M (N*m) on the certified set")
    s.add_argument("--no-track", action="store_true",
                   help="drop the track constraint (32): Theorem 1 alone")
    s.add_argument("--solver", default="CLARABEL", choices=["CLARABEL", "SCS"])
    add_estimator(s)
    s.add_argument("--name", default="synthesized", help="name stored in the gain file")
    s.set_defaults(func=handlers.cmd_gains_synth)

    e = gsub.add_parser(
        "estimator", help="give a certified K.json another estimator, certified with it",
        description="Keep K and its certificate, design the estimator for this rig and rate "
                    "(an observer from [estimator]'s noise), certify the sampled loop with it, "
                    "and write the result only if it passes.",
    )
    add_config(e)
    e.add_argument("file", type=Path, metavar="K.json", help="a gain file with a certificate")
    e.add_argument("-o", "--output", type=Path, required=True, metavar="OUT.json")
    add_estimator(e)
    e.add_argument("--name", help="name stored in the new file (default: <name>-<estimator>)")
    e.add_argument("--rate", type=positive("Hz"), metavar="HZ",
                   help="loop rate to design and certify the estimator for (default: config)")
    e.set_defaults(func=handlers.cmd_gains_estimator)

    t = gsub.add_parser(
        "timing", help="certify a K.json's tolerance of master stalls and lost replies",
        description="Search the longest master stall (periods) and the most replies lost in "
                    "a row that the sampled loop, with the file's estimator, still recovers "
                    "from, and the fewest normal cycles between such events (a dwell-time "
                    "LMI, cvxpy/Clarabel; re-checked in numpy). Writes the file with the "
                    "result; `rtctl gains verify` re-checks it and the supervisor's "
                    "stale_cycles and overrun_streak follow it.",
    )
    add_config(t)
    t.add_argument("file", type=Path, metavar="K.json", help="a gain file")
    t.add_argument("-o", "--output", type=Path, required=True, metavar="OUT.json")
    t.add_argument("--spacing-limit", type=positive_int("cycles"), metavar="CYCLES",
                   help="the most normal cycles between events a tolerance may need "
                        "(default 100)")
    t.set_defaults(func=handlers.cmd_gains_timing)

    v = gsub.add_parser(
        "verify", help="check a K.json: LMI certificate, discrete loop at the rate, track",
        description="Exit status 0 only if every check passes. A file with a bare K gets the best "
                    "certificate a solver finds for that fixed K. The sampled loop is checked "
                    "with the file's estimator (printed), or the config's where it names none.",
    )
    add_config(v)
    v.add_argument("file", type=Path, metavar="K.json", help="the gain file; - reads stdin")
    v.add_argument("--rate", type=positive("Hz"), metavar="HZ",
                   help="loop rate to check (default: config)")
    v.add_argument("--torque-limit", type=positive("N*m"), metavar="N_M",
                   help="torque limit |Kx| on the certified set must keep to (default: config)")
    v.add_argument("--no-margin", action="store_true",
                   help="skip the disturbance-margin solve")
    v.add_argument("--no-min-rate", action="store_true",
                   help="skip the scan for the lowest safe rate (seconds of loop designs): the "
                        "checks at --rate only, as the daemon runs them for an install")
    v.add_argument("--json", action="store_true", help="machine-readable verdict on stdout")
    v.set_defaults(func=handlers.cmd_gains_verify)

    i = gsub.add_parser(
        "install", help="hand a K.json to the running daemon (verified, then swapped)",
        description="The daemon re-verifies the file at its own rate and torque limit, refuses "
                    "it with the failing check named (the running gains stay), or stores it "
                    "and swaps at a cycle boundary. --offline writes the store of a stopped rig.",
    )
    add_config(i)
    add_socket(i)
    i.add_argument("file", type=Path, metavar="K.json")
    i.add_argument("--offline", action="store_true",
                   help="no daemon: verify here and write the gain store directly")
    add_state_dir(i, "with --offline: ")
    i.add_argument("--timeout-s", type=install_timeout, default=180.0, metavar="S",
                   help="how long the daemon may take to verify and swap, s (default 180, "
                        "at most 600; the daemon verifies for at most 120 s x its slowdown)")
    i.set_defaults(func=handlers.cmd_gains_install)
    li = gsub.add_parser("list", help="the gain store's versions; * marks the running one")
    add_config(li)
    add_socket(li)
    li.set_defaults(func=handlers.cmd_gains_list)
    rb = gsub.add_parser("rollback", help="re-verify and swap back to the previous version")
    add_config(rb)
    add_socket(rb)
    rb.set_defaults(func=handlers.cmd_gains_rollback)

    for name, text in (
            (CommandName.STATUS, "mode, fault, gains, state and loop figures of the daemon"),
            (CommandName.ARM, "enable the drive at zero torque; balance once x'Px <= 1"),
            (CommandName.STOP, "controlled stop: zero torque, drive disabled, IDLE"),
            (CommandName.RESET, "clear a latched fault (refused while its cause persists)")):
        c = sub.add_parser(name, help=text, description=text)
        add_config(c)
        add_socket(c)
        if name == CommandName.STATUS:
            c.add_argument("--json", action="store_true", help="the raw status object")
        c.set_defaults(func=handlers.cmd_control)

    r = sub.add_parser(
        "run", help="the control daemon (systemd runs this)",
        description="Configure the drive and encoder, then run the fixed-rate loop until "
                    "SIGTERM/SIGINT, which stops the pendulum under control first.",
    )
    add_config(r)
    r.add_argument("--gains", type=Path, metavar="K.json",
                   help="install this file at start (default: the store's current version)")
    add_state_dir(r)
    add_socket(r)
    add_lockstep(r, "for tests against `rtctl sim --lockstep`")
    r.add_argument("--arm", action="store_true", help="arm as soon as the loop runs")
    r.add_argument("--no-realtime", action="store_true",
                   help="do not try SCHED_FIFO, mlockall or cpu_dma_latency")
    add_slowdown(r, "rtctl sim")
    add_embedded_sim(r, "run the simulated rig in this process on the host-local bus "
                        "(rtctl_local; no rig, no vcan): for trying the daemon and for tests")
    r.set_defaults(func=handlers.cmd_run)

    co = sub.add_parser(
        "commission", help="the first day on a rig: cart homing, breakaway torque, stick zero",
        description="With the daemon stopped, moves the rig itself (the drive's torque limit "
                    "at [commissioning] torque_limit_Nm, 0.3 N*m) and measures: the sign of "
                    "torque against the cart's counts, both end stops, the centre and the "
                    "usable travel (home); the torque at which the cart breaks away each way "
                    "(breakaway); the stick's upright zero, its noise held still, and its sign "
                    "tilted toward +x (stick, which asks for a person at the rig). Each step "
                    "writes a new version of the commissioning record in <state_dir>/"
                    "commissioning, which the daemon takes in place of [sensors]' zeros and "
                    "signs; without one, a config with [commissioning] required = true cannot "
                    "arm. `show` prints the current record.")
    co.add_argument("step", nargs="?", default="all", choices=["all", "home", "breakaway",
                                                               "stick", "show"],
                    help="one step, or all three in order (default), or show the record")
    add_config(co)
    add_socket(co, "the daemon's control socket: if a daemon answers there, commissioning "
                   "refuses to start")
    add_state_dir(co)
    co.add_argument("--yes", action="store_true",
                    help="do not wait for a confirmation that the track is clear (the stick "
                         "step still asks for a person)")
    add_embedded_sim(co, "against the simulated rig in this process, in lockstep ([sim] says "
                         "how it is wrong); its hand holds and tilts the stick")
    co.set_defaults(func=handlers.cmd_commission)

    idf = sub.add_parser(
        "identify", help="the rig's masses, length, deadzone and friction from recordings",
        description="Fits eqs. (21)-(22) to the recorded encoder positions and the drive's "
                    "torque 0x6077 (the RUNNING stretches of each RUN.mcap, the platform "
                    "still): cart mass, stick mass and half-length, deadzone, Coulomb and "
                    "viscous friction, and the torque's delay. Torque and motion give the "
                    "masses only relative to the ballscrew's force per torque, so [plant] "
                    "ballscrew_efficiency is held unless --cart-mass-kg gives a weighed cart. "
                    "Prints each estimate with its +/-3 sigma interval and the fit's "
                    "residuals, writes a config with the estimates in [plant] and the "
                    "intervals in [plant_intervals] (which `rtctl gains synth --config` "
                    "designs over), and a PNG of the measured state against the model's. "
                    "Recordings too short, or without excitation, are refused with what is "
                    "missing. --excite asks the running daemon for a cart reference its loop "
                    "follows (so that friction does not hold the cart) and a PRBS torque, "
                    "both bounded by what its gains' certificate leaves; --round-trip does "
                    "record, identify, synth, verify and balance on the embedded simulator.")
    idf.add_argument("recordings", nargs="*", type=Path, metavar="RUN.mcap",
                     help="recordings of balancing runs (rtctl run records every run)")
    add_config(idf)
    idf.add_argument("-o", "--output", type=Path, metavar="F.toml",
                     help="the config to write (default: identified.toml)")
    idf.add_argument("--plot", type=Path, metavar="F.png",
                     help="the plot to write (default: the output's name, .png)")
    idf.add_argument("--no-plot", action="store_true", help="write no plot")
    idf.add_argument("--cart-mass-kg", type=positive("kg"), metavar="KG",
                     help="the cart as weighed: the efficiency is then fitted instead")
    idf.add_argument("--excite", action="store_true",
                     help="ask the running daemon (--socket) for a cart reference and a "
                          "PRBS torque while it balances, for --seconds, and say where it "
                          "is recorded")
    idf.add_argument("--amplitude-Nm", type=positive("N*m"), metavar="NM",
                     help="with --excite: the PRBS amplitude (default: 0.8 of what the "
                          "running gains allow beside the cart reference; more is refused)")
    idf.add_argument("--cart-speed-mps", type=positive("m/s", zero_ok=True), metavar="MPS",
                     help="with --excite: the cart reference's speed between its turns "
                          "(default 0.08 m/s, less where the gains leave less room; 0: no "
                          "reference, the PRBS alone)")
    idf.add_argument("--cart-amplitude-m", type=positive("m"), metavar="M",
                     help="with --excite: how far the cart reference goes each way (default "
                          "0.05 m, less where the gains leave less room)")
    idf.add_argument("--bit-s", type=positive("s"), metavar="S",
                     help="with --excite: how long each PRBS level is held (default 0.1 s: "
                          "power up to ~4 Hz around the pendulum's ~1 Hz; longer holds "
                          "move the cart further each way)")
    idf.add_argument("--seconds", type=positive("s"), metavar="S",
                     help="with --excite or --round-trip: how long to excite (default 60 s)")
    add_socket(idf)
    idf.add_argument("--round-trip", action="store_true",
                     help="on the embedded simulator: record, identify, synth, verify, "
                          "balance (--config: configs/sim-identify.toml)")
    idf.add_argument("--out-dir", type=Path, metavar="DIR",
                     help="with --round-trip: where its files go (default: "
                          "./identify-round-trip)")
    idf.set_defaults(func=handlers.cmd_identify)

    w = sub.add_parser(
        "watch", help="live view of every rig (or some) over Zenoh: one row per rig",
        description="Connects to the Zenoh router, lists the rigs that are up (their "
                    "liveliness tokens rtctl/<rig>) and follows their status and events: a "
                    "row per rig, refreshed twice a second (each second when not a terminal), "
                    "and a line when a rig joins or leaves. Waits for the router and for rigs "
                    "that are not up yet. Exit status 0 if a rig's status was seen, 1 if none.")
    w.add_argument("--rig", action="append", metavar="NAME",
                   help="follow only this rig ([rig] name; the simulator's is 'sim'); "
                        "repeatable (default: every rig)")
    add_zenoh_client(w)
    w.add_argument("--max-rigs", type=positive_int("rigs"), default=MAX_RIGS, metavar="N",
                   help=f"rows kept at most (default {MAX_RIGS}): a new rig takes the row of "
                        "the one gone longest, else its messages are ignored and counted")
    w.add_argument("--forget-after-s", type=positive("s"), default=FORGET_AFTER_S,
                   metavar="S", help="a rig gone this long loses its row (default "
                                     f"{FORGET_AFTER_S:g} s)")
    w.set_defaults(func=handlers.cmd_watch)
    fx = sub.add_parser(
        "foxglove", help="one rig live in Foxglove: a Foxglove WebSocket server fed from Zenoh",
        description="Follows one rig through the Zenoh router and serves it to Foxglove "
                    "(Open connection, Foxglove WebSocket, ws://HOST:PORT) with the channels "
                    "and schemas of its recordings, so configs/foxglove/rtctl-layout.json "
                    "shows it live: state, command and timing at the loop's rate, the 3D scene "
                    "and its frames (/scene, /tf) at 50 Hz, events, status, gains. Runs on any "
                    "machine that reaches the router; sends nothing to the rig. Exit status 0 "
                    "if anything of the rig was served, 1 if nothing was.")
    fx.add_argument("--rig", type=rig_name, default="sim", metavar="NAME",
                    help="the rig to follow ([rig] name; default 'sim', the simulator's)")
    add_zenoh_client(fx)
    add_config(fx)
    fx.add_argument("--host", default="127.0.0.1", metavar="ADDR",
                    help="address to serve on (default 127.0.0.1, this machine only; 0.0.0.0 "
                         "for the lab network)")
    fx.add_argument("--port", type=port, default=8765, metavar="PORT",
                    help="TCP port to serve on (default 8765, Foxglove's; 0: any free one)")
    fx.set_defaults(func=handlers.cmd_foxglove)
    ro = sub.add_parser(
        "router", help="the Zenoh router that rigs and watchers meet at (one per host or lab)",
        description="A router-mode Zenoh session of the eclipse-zenoh package (zenohd is not "
                    "packaged for pip or Debian). Rigs are Zenoh clients of it, so any number "
                    "share one host; `rtctl watch --connect` reaches them all through it. "
                    "With --credentials, only sessions that log in are admitted, and each "
                    "user may publish only under rtctl/<its name>: a rig's user is its [rig] "
                    "name (its zenoh_config's transport.auth.usrpwd), so no session can speak "
                    "for another rig. Runs until SIGINT/SIGTERM.")
    ro.add_argument("--listen", action="append", metavar="tcp/HOST:PORT",
                    help=f"endpoint to listen on, repeatable (default {ROUTER_ENDPOINT}, this "
                         "host only; tcp/0.0.0.0:7447 for watchers on the lab network)")
    ro.add_argument("--credentials", type=Path, metavar="FILE",
                    help="Zenoh's user:password dictionary, a line per user (a rig's user is "
                         "its [rig] name); enables the login and the access control")
    ro.add_argument("--tls-certificate", type=Path, metavar="PEM",
                    help="the certificate tls/ endpoints present (with --tls-key): the "
                         "logins and telemetry then cross the lab network encrypted")
    ro.add_argument("--tls-key", type=Path, metavar="PEM", help="its private key")
    ro.set_defaults(func=handlers.cmd_router)
    pl = sub.add_parser("plot", help="the paper's Figure 4 for a recorded run (PNG)")
    add_config(pl)
    pl.add_argument("recording", type=Path, metavar="RUN.mcap")
    pl.add_argument("-o", "--output", type=Path, metavar="fig.png")
    pl.set_defaults(func=handlers.cmd_plot)
    rec = sub.add_parser("record", help="recordings (MCAP)")
    rsub = rec.add_subparsers(dest="record_command", required=True, metavar="ACTION")
    ri = rsub.add_parser("info", help="duration, topics, message counts, faults")
    ri.add_argument("recording", type=Path, metavar="RUN.mcap")
    ri.set_defaults(func=handlers.cmd_record_info)

    b = sub.add_parser(
        "bench", help="performance against this machine's own limit (cyclictest)",
        description="Wake-up jitter of the loop vs cyclictest in the same run, cycle cost, "
                    "reaction latency, top rate, telemetry, synthesis, bus load; writes "
                    "bench-report.json and bench-report.md and prints the table. Goals are "
                    "reported as met / not met with their ratio.")
    b.add_argument("--quick", action="store_true",
                   help="10 s runs (about 2 minutes in all); the full run takes 60 s runs and "
                        "a 10-minute telemetry soak (about 15 minutes)")
    b.add_argument("--seconds", type=positive("s"), metavar="S",
                   help="plant seconds per timed run instead of --quick's 10 or the full 60")
    b.add_argument("-o", "--output", type=Path, default=Path("bench-report.json"),
                   metavar="FILE.json")
    b.set_defaults(func=handlers.cmd_bench)

    d = sub.add_parser(
        "demo", help="the simulated rig and the daemon in one process: the paper's scenario",
        description="Runs the simulator and the daemon on the host-local CAN bus "
                    "(rtctl_local), arms, balances from the paper's x0 under the paper's "
                    "platform motion, prints a live status line and a summary; exit status 0 "
                    "only if it balanced without a fault, a fall or an end-stop hit. By "
                    "default in lockstep (the simulator advances one period per SYNC): "
                    "deterministic, and faster than real time. --realtime runs the 1 kHz loop "
                    "on the clock; simulator and daemon then share one interpreter, and on a "
                    "busy machine the supervisor may rightly stop the run for late or missing "
                    "frames (the HIL suite runs them as separate processes).",
    )
    d.add_argument("--seconds", type=positive("s"), default=20.0, metavar="S",
                   help="plant time to run, s (default 20)")
    d.add_argument("--gains", type=Path, metavar="K.json",
                   help="gain file (default: configs/gains/paper-observer.json, the paper's K* "
                        "with the observer; configs/gains/paper.json is K* with the paper's "
                        "finite differences)")
    d.add_argument("--encoder-noise-counts", type=positive("counts", zero_ok=True), default=0.0,
                   metavar="SIGMA", help="Gaussian noise on both encoders, 1 sigma in counts "
                                         "(default 0: quantization only)")
    d.add_argument("--realtime", action="store_true",
                   help="the loop on the wall clock at the configured rate, not lockstep")
    d.add_argument("--quiet", action="store_true", help="no live status line")
    d.add_argument("--master-stall", type=timing_fault("stall"), action="append", default=[],
                   metavar="AT_S:PERIODS",
                   help="lockstep only, repeatable: the loop misses PERIODS SYNC periods from "
                        "plant time AT_S s (a stalled process), the plant running on with the "
                        "torque held, e.g. 2.0:3")
    d.add_argument("--late-cycle", type=timing_fault("late"), action="append", default=[],
                   metavar="AT_S:FRACTION",
                   help="lockstep only, repeatable: the SYNC due at AT_S s goes out FRACTION "
                        "(0..1) of a period late, e.g. 2.0:0.6")
    d.set_defaults(func=handlers.cmd_demo)

    m = sub.add_parser(
        "sim", help="run the simulated rig (CiA 402 drive + CiA 406 encoder) on a CAN bus",
        description="The paper's pendulum physics behind simulated CANopen devices, until "
                    "SIGINT/SIGTERM. Faults come from --scenario (TOML [[step]] tables) or "
                    "--fault FAULT@AT_S[:name=value,...], e.g. drop@2.0:node=encoder,count=3. "
                    f"Faults: {', '.join(Fault)} (catch: the stick put back at x0 and "
                    "held; derate:torque_Nm=T: the drive's own torque limit falls to T N*m, "
                    "below 0x6072, as its I2t protection does).",
    )
    add_config(m, "configs/sim.toml, the simulated rig")
    m.add_argument("--interface", help="python-can interface (default: config [bus])")
    m.add_argument("--channel", help="CAN channel, e.g. vcan0 (default: config [bus])")
    m.add_argument("--scenario", type=Path, metavar="F", help="fault scenario TOML")
    m.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="a fault step FAULT@AT_S[:name=value,...]; repeatable")
    m.add_argument("--faults-from-stdin", action="store_true",
                   help="also take steps from stdin while running, one per line: "
                        "FAULT[:name=value,...] now, or FAULT@AT_S[:...]")
    add_lockstep(m, "advance one loop period per SYNC instead of following the wall clock")
    m.add_argument("--rate", type=positive("Hz"), metavar="HZ",
                   help="loop rate the lockstep period and physics thread use (default: config)")
    add_slowdown(m, "rtctl run")
    m.add_argument("--seconds", type=positive("s"), metavar="S",
                   help="stop after S seconds of simulated time (default: run until signalled)")
    m.set_defaults(func=handlers.cmd_sim)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except USER_ERRORS as exc:
        print(f"rtctl: {exc}", file=sys.stderr)
        return exit_status_of(exc)
    except KeyboardInterrupt:
        return 128 + signal.SIGINT
    except Exception:  # a bug: its traceback, and a status no other outcome has
        traceback.print_exc()
        print(f"rtctl {__version__}: this is a bug in rtctl (exit status {ExitStatus.BUG})",
              file=sys.stderr)
        return ExitStatus.BUG


if __name__ == "__main__":
    sys.exit(main())
