"""`rtctl …` sub-commands: parse the arguments, call the library, print the result.

Each command imports what it needs when it runs: `rtctl status` or `rtctl arm` on a
small lab PC (or in the HIL suite's slow VM) should not wait for numpy and scipy.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import shlex
import signal
import sys
import traceback
from pathlib import Path

from rtctl import __version__
from rtctl.config import DEFAULT_CONFIG, EstimatorKind, load_config
from rtctl.errors import USER_ERRORS, ExitStatus, describe_exit_statuses, exit_status_of
from rtctl.runtime import control
from rtctl.runtime.commands import CommandName
from rtctl.sim.faults import Fault
from rtctl.telemetry.keyspace import ROUTER_ENDPOINT
from rtctl.telemetry.watch import FORGET_AFTER_S, MAX_RIGS


def _weights(text: str) -> list[float]:
    try:
        weights = [float(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected two comma-separated numbers w_tau_inv,w_Y, got {text!r}") from None
    if len(weights) != 2 or not all(math.isfinite(w) and w >= 0 for w in weights):
        raise argparse.ArgumentTypeError(
            f"expected two finite numbers >= 0, w_tau_inv,w_Y, got {text!r}")
    return weights


def _positive(unit: str, zero_ok: bool = False):
    """An argparse type: a finite number > 0 (>= 0 if zero_ok), in `unit` (negatives, nan and
    inf refused)."""
    least = ">= 0" if zero_ok else "> 0"

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number in {unit}, got {text!r}") from None
        if not (math.isfinite(value) and (value > 0 or (zero_ok and value == 0))):
            raise argparse.ArgumentTypeError(f"must be a finite number {least} {unit}, got "
                                             f"{text!r}")
        return value
    return parse


def _positive_int(unit: str, top: int = 100_000):
    """An argparse type: a whole number 1..top of `unit`."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number of {unit}, got "
                                             f"{text!r}") from None
        if not 1 <= value <= top:
            raise argparse.ArgumentTypeError(f"must be 1..{top} {unit}, got {text!r}")
        return value
    return parse


def _port(text: str) -> int:
    """An argparse type: a TCP port, 0 (any free one) to 65535."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a TCP port number, got {text!r}") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"a TCP port is 0..65535, got {text!r}")
    return value


def _timing_fault(kind: str):
    """`AT_S:N` for the demo's --master-stall (N periods) or --late-cycle (N: a fraction)."""
    form = ("AT_S:PERIODS (plant s, then whole SYNC periods >= 1)" if kind == "stall"
            else "AT_S:FRACTION (plant s, then a fraction of a period in (0, 1))")

    def parse(text: str):
        from rtctl.lockstep import LateCycle, MasterStall

        at, _, n = text.partition(":")
        try:
            at_s, value = float(at), (int(n) if kind == "stall" else float(n))
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {form}, got {text!r}") from None
        if not math.isfinite(at_s) or at_s < 0:
            raise argparse.ArgumentTypeError(f"AT_S must be a plant time >= 0 s, got {at!r}")
        try:
            return MasterStall(at_s, value) if kind == "stall" else LateCycle(at_s, value)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(f"{exc} (in {text!r})") from None
    return parse


def _install_timeout(text: str) -> float:
    """--timeout-s: > 0 and no further ahead than the daemon takes a deadline."""
    from rtctl.runtime.control import MAX_DEADLINE_S

    value = _positive("s")(text)
    if value > MAX_DEADLINE_S:
        raise argparse.ArgumentTypeError(f"at most {MAX_DEADLINE_S:g} s (the daemon refuses a "
                                         f"deadline further ahead), got {text!r}")
    return value


def _add_socket(p: argparse.ArgumentParser) -> None:
    p.add_argument("--socket", type=Path, default=None, metavar="PATH",
                   help="the daemon's control socket (default: [paths] control_socket)")


def _add_estimator(p: argparse.ArgumentParser) -> None:
    p.add_argument("--estimator", default="observer", choices=[str(k) for k in EstimatorKind],
                   help="the estimator stored with K and certified with it: observer (a "
                        "steady-state Kalman filter at the config's rate, from [estimator]'s "
                        "noise; the default), filtered ([estimator] cutoff_hz) or "
                        "finite_difference (the paper's)")


def _add_zenoh_client(p: argparse.ArgumentParser) -> None:
    """How a command reaches the rigs' Zenoh router, and for how long it stays."""
    p.add_argument("--connect", default=ROUTER_ENDPOINT, metavar="tcp/HOST:PORT",
                   help=f"the Zenoh router (default {ROUTER_ENDPOINT}: `rtctl router` here)")
    p.add_argument("--seconds", type=_positive("s"), metavar="S", help="stop after S seconds")
    p.add_argument("--user", metavar="NAME",
                   help="log in to a router started with --credentials as this user")
    p.add_argument("--password-file", type=Path, metavar="FILE",
                   help="with --user: the file whose first line is its password")
    p.add_argument("--tls-root-ca", type=Path, metavar="PEM",
                   help="for --connect tls/HOST:PORT: the certificate that signed the "
                        "router's")


def _add_config(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, default=None, metavar="F",
                   help=f"rig config TOML (default: {DEFAULT_CONFIG})")


def cmd_gains_synth(args: argparse.Namespace) -> int:
    from rtctl.design import gains
    from rtctl.design.plant import rig_polytope
    from rtctl.design.workflow import (
        checks_record,
        describe_polytope,
        design_estimator,
        design_record,
        encoder_counts,
        format_judgement,
        judge,
        load_synth,
    )

    cfg = load_config(args.config)
    model = rig_polytope(cfg)
    synth = load_synth()
    weights = args.weights or [cfg.design.weight_tau_inv, cfg.design.weight_Y]
    opts = synth.SynthOptions(
        gamma0=args.gamma0 if args.gamma0 is not None else cfg.design.gamma0,
        weight_tau_inv=weights[0], weight_Y=weights[1], track=not args.no_track,
        torque_limit_Nm=args.torque_limit, margin=cfg.design.lmi_margin, solver=args.solver,
    )
    print(describe_polytope(cfg, model))
    if args.free_disturbance:
        d = synth.synthesize_free_disturbance(model, opts)
        w = ", ".join(f"[{lo:.4g}, {hi:.4g}]" for lo, hi in zip(d.w_lower, d.w_upper, strict=True))
        print(f"problem (15): certified disturbance bounds per channel {w} "
              f"(design bounds {model.w_upper.tolist()})")
    else:
        d = synth.synthesize(model, opts)
    print(f"problem {d.problem}: {d.solver} {d.status}, objective {d.objective:.4f}, "
          f"synthesis time {d.wall_s:.3f} s (canonicalization + solve; solver {d.solve_s:.3f} s)")
    print("K = [" + " ".join(f"{k:.4f}" for k in d.K.ravel()) + "]"
          f"  tau_inv = {d.cert.tau_inv:.4f}  eps = {d.cert.eps:.4g}")
    gain = gains.GainFile(
        K=d.K, cert=d.cert, name=args.name,
        description=f"problem {d.problem} on rig '{cfg.rig.name}'",
        design=design_record(cfg, model, d.problem, opts, d.w_upper, d.w_lower),
        solver={"name": d.solver, "status": d.status, "objective": d.objective,
                "wall_s": d.wall_s, "solve_s": d.solve_s},
        estimator=design_estimator(cfg, model, args.estimator),
    )
    rate = cfg.control.rate_hz
    print(f"estimator: {gain.estimator.describe()}")
    j = judge(model, gain, rate, cfg.control.torque_limit_Nm, cfg.design.check_tol,
              est=gain.estimator, counts=encoder_counts(cfg))
    if not j.report.passed:
        print(format_judgement(j))
        failed = "; ".join(c.name for c in j.report.failed())
        print(f"rtctl gains synth: the solver said {d.status}, but the result fails: {failed};"
              f" {args.output} not written", file=sys.stderr)
        return ExitStatus.FAILED
    gain.checks = checks_record(j)
    sha = gains.save(gain, args.output)
    print(f"certified at {rate:g} Hz with the {args.estimator} estimator (minimum safe rate "
          f"{j.report.min_stable_rate_hz:.0f} Hz, disturbance margin {j.alpha:.3f}, sampled "
          f"{j.report.sampled_margin:.2f}); wrote {args.output} (sha256 {sha[:12]})")
    return ExitStatus.OK


def cmd_gains_verify(args: argparse.Namespace) -> int:
    import numpy as np

    from rtctl.design import gains
    from rtctl.design.gain_text import read_stream
    from rtctl.design.plant import rig_polytope
    from rtctl.design.workflow import encoder_counts, estimator_for, format_judgement, judge

    cfg = load_config(args.config)
    model = rig_polytope(cfg)
    source = str(args.file)
    gain = (gains.parse(read_stream(sys.stdin.buffer), "<stdin>") if source == "-"
            else gains.load(args.file))
    rate = args.rate if args.rate is not None else cfg.control.rate_hz
    torque = args.torque_limit if args.torque_limit is not None else cfg.control.torque_limit_Nm
    est = estimator_for(gain, cfg)
    if not args.json:
        print(f"{source}: {gain.id}  K = " + str(np.round(gain.K, 4).tolist()))
        print(f"estimator: {est.describe()}"
              + ("" if gain.estimator is not None else " (from the config: the file names none)"))
    j = judge(model, gain, rate, torque, cfg.design.check_tol,
              with_margin=not args.no_margin, est=est, counts=encoder_counts(cfg),
              min_rate=not args.no_min_rate)
    if args.json:
        print(json.dumps({"passed": j.report.passed,
                          "failed": [c.name for c in j.report.failed()],
                          "timing_holds": j.timing_holds,
                          "min_stable_rate_hz": j.report.min_stable_rate_hz,
                          "report": format_judgement(j)}))
        return ExitStatus.OK if j.report.passed else ExitStatus.FAILED
    print(format_judgement(j))
    # Verified as stored, never redesigned: the daemon's install runs this very check at
    # its rate, then runs the file's observer matrices as they are.
    if est.observer is not None and est.observer.rate_hz != rate and source != "-":
        out = args.file.with_name(f"{args.file.stem}-{rate:g}hz.json")
        config = [] if args.config is None else ["--config", str(args.config)]
        print(f"a file for {rate:g} Hz, its observer designed for that rate and certified: "
              + shlex.join(["rtctl", "gains", "estimator", source, "--rate", f"{rate:g}",
                            *config, "-o", str(out)]))
    return ExitStatus.OK if j.report.passed else ExitStatus.FAILED


def cmd_gains_estimator(args: argparse.Namespace) -> int:
    from rtctl.design import gains
    from rtctl.design.plant import rig_polytope
    from rtctl.design.workflow import format_judgement, with_estimator

    cfg = load_config(args.config)
    if args.rate is not None:  # the estimator designed and certified for that loop rate
        cfg = dataclasses.replace(cfg, control=dataclasses.replace(cfg.control,
                                                                   rate_hz=args.rate))
    model = rig_polytope(cfg)
    new, j = with_estimator(cfg, model, gains.load(args.file), args.estimator, args.name)
    print(f"estimator: {new.estimator.describe()}")
    print(format_judgement(j))
    if not j.report.passed:
        print(f"rtctl gains estimator: {new.name} fails with this estimator; {args.output} "
              "not written", file=sys.stderr)
        return ExitStatus.FAILED
    sha = gains.save(new, args.output)
    print(f"wrote {args.output} ({new.name}, sha256 {sha[:12]})")
    return ExitStatus.OK


def cmd_gains_timing(args: argparse.Namespace) -> int:
    from rtctl.design import gains, timing
    from rtctl.design.plant import rig_polytope
    from rtctl.design.workflow import check_shape, with_timing

    cfg = load_config(args.config)
    model = rig_polytope(cfg)
    gain = gains.load(args.file)
    check_shape(model, gain.K, str(args.file))
    limit = args.spacing_limit or timing.SPACING_LIMIT_CYCLES
    new, cert = with_timing(cfg, model, gain, limit)
    if cert is None:
        print(f"rtctl gains timing: {gain.id}: not even one lost reply or a one-period stall "
              f"is certified with events {limit} cycles apart at "
              f"{cfg.control.rate_hz:g} Hz; {args.output} not written", file=sys.stderr)
        return ExitStatus.FAILED
    limits = timing.supervisor_limits(cert)
    print(f"timing faults certified: {cert.describe()}")
    print(f"  events at least {1000 * timing.spacing_s(cert):g} ms apart; the supervisor's "
          f"limits: stale_cycles {limits['stale_cycles']}, overrun_streak "
          f"{limits['overrun_streak']}")
    sha = gains.save(new, args.output)
    print(f"wrote {args.output} ({new.name}, sha256 {sha[:12]})")
    return ExitStatus.OK


def _socket(args: argparse.Namespace) -> Path:
    if args.socket is not None:
        return args.socket
    return Path(load_config(args.config).paths.control_socket)


def _print_reply(reply: dict) -> int:
    if not reply.get("ok"):
        print(f"rtctl: {reply.get('error', 'refused')}", file=sys.stderr)
        if reply.get("report"):
            print(reply["report"], file=sys.stderr)
        return ExitStatus.FAILED
    for key in ("message",):
        if key in reply:
            print(reply[key])
    return ExitStatus.OK


def cmd_control(args: argparse.Namespace) -> int:
    """status / arm / stop / reset over the control socket."""
    request = {"cmd": args.command,
               **({"percentiles": True} if args.command == CommandName.STATUS else {})}
    reply = control.call(_socket(args), request)
    if args.command == CommandName.STATUS and reply.get("ok"):
        if args.json:
            print(json.dumps(reply, indent=2))
            return ExitStatus.OK
        print(format_status(reply))
        return ExitStatus.OK
    return _print_reply(reply)


def format_status(r: dict) -> str:
    s = r["state"]
    lp = r["loop"]
    wake = lp.get("wake_error_us") or {}
    lines = [
        f"mode {r['mode']}" + (f"  fault {r['cause']}: {r['cause_text']}"
                               + (f" ({r['cause_figures']})" if r.get("cause_figures") else "")
                               if r["cause"] != "NONE" else ""),
        f"gains {r['gains']} (version {r['gains_version']}), {r['rate_hz']:g} Hz, "
        f"cycle {r['cycle']}",
        f"x_c {s['x_c_m']:+.4f} m  xdot_c {s['xdot_c_mps']:+.4f} m/s  theta "
        f"{s['theta_rad']:+.4f} rad  thetadot {s['thetadot_radps']:+.4f} rad/s",
        f"x'Px {r['xPx']:.3f} (capture <= 1, ultimate bound {r['tau_inv']:.3g}); torque "
        f"{r['torque_cmd_Nm']:+.3f} N*m; drive {r['drive_state']} ({r['statusword']})",
        f"loop: {lp['cycles']} cycles, {lp['late']} late, TPDOs missing "
        f"{lp['drive_tpdo_missing']}/{lp['encoder_tpdo_missing']} (drive/encoder), replies "
        f"crossed into the next cycle {lp['replies_crossed']}, discarded "
        f"{lp['replies_discarded']}"
        + (f"; wake error p50 {wake['p50']:.0f} us p99 {wake['p99']:.0f} us max "
           f"{wake['max']:.0f} us" if wake else ""),
        f"saturated cycles {r['saturated_cycles']}, left the certified set "
        f"{r['left_set_events']} time(s)",
    ]
    if r.get("realtime"):
        lines.append(f"realtime: {r['realtime']}")
    if r.get("commissioning"):
        lines.append(f"commissioning: {r['commissioning']}")
    return "\n".join(lines)


def cmd_gains_install(args: argparse.Namespace) -> int:
    from rtctl.design.gain_text import read_stream, read_text

    if args.offline:
        return install_offline(args)
    text = read_stream(sys.stdin.buffer) if str(args.file) == "-" else read_text(args.file)
    reply = control.call(_socket(args), {"cmd": CommandName.GAINS_INSTALL, "file": text,
                                         "name": str(args.file)}, timeout=args.timeout_s)
    if reply.get("ok"):
        print(f"installed as version {reply['version']}: {reply['message']}")
        return ExitStatus.OK
    return _print_reply(reply)


def install_offline(args: argparse.Namespace) -> int:
    """Provisioning a stopped rig: verify here, write the store directly."""
    from rtctl.design import gains
    from rtctl.design.plant import rig_polytope
    from rtctl.design.workflow import estimator_for, format_judgement, judge
    from rtctl.runtime.gain_store import GainStore

    cfg = load_config(args.config)
    model = rig_polytope(cfg)
    gain = gains.load(args.file)
    j = judge(model, gain, cfg.control.rate_hz, cfg.control.torque_limit_Nm,
              cfg.design.check_tol, with_margin=False, est=estimator_for(gain, cfg),
              min_rate=False)
    if not j.report.passed:
        print(format_judgement(j), file=sys.stderr)
        print(f"rtctl: {args.file} refused at {cfg.control.rate_hz:g} Hz; the store is "
              "unchanged", file=sys.stderr)
        return ExitStatus.FAILED
    store = GainStore(Path(args.state_dir or cfg.paths.state_dir) / "gains")
    version = store.add(gain)
    store.activate(version)
    print(f"installed {gain.id} as version {version} in {store.root} (offline)")
    return ExitStatus.OK


def cmd_gains_list(args: argparse.Namespace) -> int:
    reply = control.call(_socket(args), {"cmd": CommandName.GAINS_LIST})
    if not reply.get("ok"):
        return _print_reply(reply)
    for v in reply["versions"]:
        mark = "*" if v["version"] == reply["current"] else " "
        print(f"{mark} {v['version']:4d}  {v['file']}")
    return ExitStatus.OK


def cmd_gains_rollback(args: argparse.Namespace) -> int:
    reply = control.call(_socket(args), {"cmd": CommandName.GAINS_ROLLBACK}, timeout=180)
    if reply.get("ok"):
        print(f"rolled back to version {reply['version']}: {reply['message']}")
        return ExitStatus.OK
    return _print_reply(reply)


def cmd_run(args: argparse.Namespace) -> int:
    from rtctl.runtime.service import run_daemon

    return run_daemon(args)


def cmd_identify(args: argparse.Namespace) -> int:
    from rtctl.apps.identify import run

    return run(args)


def cmd_commission(args: argparse.Namespace) -> int:
    from rtctl.apps.commission import run

    return run(args)


def cmd_demo(args: argparse.Namespace) -> int:
    from rtctl.apps.demo import run_demo

    timing = [*args.master_stall, *args.late_cycle]
    if timing and args.realtime:
        print("rtctl demo: --master-stall and --late-cycle replay the master's timing in "
              "lockstep; on the clock the host makes its own", file=sys.stderr)
        return ExitStatus.USAGE
    return run_demo(args.seconds, args.gains, args.realtime, quiet=args.quiet,
                    encoder_noise_counts=args.encoder_noise_counts, timing=timing)


def cmd_sim(args: argparse.Namespace) -> int:
    from rtctl.sim.service import run_simulator

    return run_simulator(args)


def _zenoh_client(args: argparse.Namespace, command: str
                  ) -> tuple[tuple[str, str] | None, str | None] | None:
    """`_add_zenoh_client`'s options: (login, root CA PEM); None (said) if they do not go
    together."""
    from rtctl.telemetry.credentials import pem, read_password

    if (args.user is None) != (args.password_file is None):
        print(f"rtctl {command}: --user and --password-file go together: the login of a "
              "router started with --credentials", file=sys.stderr)
        return None
    login = None if args.user is None else (args.user, read_password(args.password_file))
    root_ca = None if args.tls_root_ca is None else pem(args.tls_root_ca, "--tls-root-ca")
    return login, root_ca


def cmd_watch(args: argparse.Namespace) -> int:
    from rtctl.telemetry.watch import watch

    if (client := _zenoh_client(args, "watch")) is None:
        return ExitStatus.USAGE
    return watch(args.rig, args.connect, args.seconds, args.max_rigs, args.forget_after_s,
                 *client)


def cmd_foxglove(args: argparse.Namespace) -> int:
    from rtctl.telemetry.foxglove import RigView

    try:
        from rtctl.telemetry.live import serve
    except ImportError as exc:
        if exc.name != "foxglove":
            raise
        print("rtctl foxglove needs foxglove-sdk, which the daemon's install leaves out: "
              "pip install 'rtctl[live]'", file=sys.stderr)
        return ExitStatus.UNAVAILABLE
    if (client := _zenoh_client(args, "foxglove")) is None:
        return ExitStatus.USAGE
    cfg = load_config(args.config)
    print(f"the scene's sizes and platform profile: {cfg.source or '(defaults)'}", flush=True)
    return serve(args.rig, args.connect, args.host, args.port, RigView.of(cfg), *client,
                 seconds=args.seconds)


def cmd_router(args: argparse.Namespace) -> int:
    from rtctl.telemetry.router import run_router

    if (args.tls_certificate is None) != (args.tls_key is None):
        print("rtctl router: --tls-certificate and --tls-key go together", file=sys.stderr)
        return ExitStatus.USAGE
    tls = None if args.tls_key is None else (args.tls_certificate, args.tls_key)
    return run_router(args.listen or [ROUTER_ENDPOINT], args.credentials, tls)


def cmd_plot(args: argparse.Namespace) -> int:
    from rtctl.telemetry.report import plot

    out = args.output or args.recording.with_suffix(".png")
    print(f"wrote {plot(args.recording, out, load_config(args.config).supervisor)}")
    return ExitStatus.OK


def cmd_record_info(args: argparse.Namespace) -> int:
    from rtctl.telemetry.report import info

    print(info(args.recording))
    return ExitStatus.OK


def cmd_bench(args: argparse.Namespace) -> int:
    from rtctl.apps.bench.run import run_bench

    return run_bench(args.quick, args.output, args.seconds)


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
    _add_config(s)
    s.add_argument("-o", "--output", type=Path, required=True, metavar="K.json")
    s.add_argument("--weights", type=_weights, metavar="W_TAU,W_Y",
                   help="objective weights of tau_inv and ||Y|| (default from config: 50,1)")
    s.add_argument("--gamma0", type=_positive("m"),
                   help="bound on the ultimate set's major semi-axis, m")
    s.add_argument("--free-disturbance", action="store_true",
                   help="problem (15): the disturbance bounds become decision variables")
    s.add_argument("--torque-limit", type=_positive("N*m"), metavar="N_M",
                   help="also require |Kx| <= N_M (N*m) on the certified set")
    s.add_argument("--no-track", action="store_true",
                   help="drop the track constraint (32): Theorem 1 alone")
    s.add_argument("--solver", default="CLARABEL", choices=["CLARABEL", "SCS"])
    _add_estimator(s)
    s.add_argument("--name", default="synthesized", help="name stored in the gain file")
    s.set_defaults(func=cmd_gains_synth)

    e = gsub.add_parser(
        "estimator", help="give a certified K.json another estimator, certified with it",
        description="Keep K and its certificate, design the estimator for this rig and rate "
                    "(an observer from [estimator]'s noise), certify the sampled loop with it, "
                    "and write the result only if it passes.",
    )
    _add_config(e)
    e.add_argument("file", type=Path, metavar="K.json", help="a gain file with a certificate")
    e.add_argument("-o", "--output", type=Path, required=True, metavar="OUT.json")
    _add_estimator(e)
    e.add_argument("--name", help="name stored in the new file (default: <name>-<estimator>)")
    e.add_argument("--rate", type=_positive("Hz"), metavar="HZ",
                   help="loop rate to design and certify the estimator for (default: config)")
    e.set_defaults(func=cmd_gains_estimator)

    t = gsub.add_parser(
        "timing", help="certify a K.json's tolerance of master stalls and lost replies",
        description="Search the longest master stall (periods) and the most replies lost in "
                    "a row that the sampled loop, with the file's estimator, still recovers "
                    "from, and the fewest normal cycles between such events (a dwell-time "
                    "LMI, cvxpy/Clarabel; re-checked in numpy). Writes the file with the "
                    "result; `rtctl gains verify` re-checks it and the supervisor's "
                    "stale_cycles and overrun_streak follow it.",
    )
    _add_config(t)
    t.add_argument("file", type=Path, metavar="K.json", help="a gain file")
    t.add_argument("-o", "--output", type=Path, required=True, metavar="OUT.json")
    t.add_argument("--spacing-limit", type=_positive_int("cycles"), metavar="CYCLES",
                   help="the most normal cycles between events a tolerance may need "
                        "(default 100)")
    t.set_defaults(func=cmd_gains_timing)

    v = gsub.add_parser(
        "verify", help="check a K.json: LMI certificate, discrete loop at the rate, track",
        description="Exit status 0 only if every check passes. A file with a bare K gets the best "
                    "certificate a solver finds for that fixed K. The sampled loop is checked "
                    "with the file's estimator (printed), or the config's where it names none.",
    )
    _add_config(v)
    v.add_argument("file", type=Path, metavar="K.json", help="the gain file; - reads stdin")
    v.add_argument("--rate", type=_positive("Hz"), metavar="HZ",
                   help="loop rate to check (default: config)")
    v.add_argument("--torque-limit", type=_positive("N*m"), metavar="N_M",
                   help="torque limit |Kx| on the certified set must keep to (default: config)")
    v.add_argument("--no-margin", action="store_true",
                   help="skip the disturbance-margin solve")
    v.add_argument("--no-min-rate", action="store_true",
                   help="skip the scan for the lowest safe rate (seconds of loop designs): the "
                        "checks at --rate only, as the daemon runs them for an install")
    v.add_argument("--json", action="store_true", help="machine-readable verdict on stdout")
    v.set_defaults(func=cmd_gains_verify)

    i = gsub.add_parser(
        "install", help="hand a K.json to the running daemon (verified, then swapped)",
        description="The daemon re-verifies the file at its own rate and torque limit, refuses "
                    "it with the failing check named (the running gains stay), or stores it "
                    "and swaps at a cycle boundary. --offline writes the store of a stopped rig.",
    )
    _add_config(i)
    _add_socket(i)
    i.add_argument("file", type=Path, metavar="K.json")
    i.add_argument("--offline", action="store_true",
                   help="no daemon: verify here and write the gain store directly")
    i.add_argument("--state-dir", type=Path, metavar="DIR",
                   help="with --offline: the state directory (default: [paths] state_dir)")
    i.add_argument("--timeout-s", type=_install_timeout, default=180.0, metavar="S",
                   help="how long the daemon may take to verify and swap, s (default 180, "
                        "at most 600; the daemon verifies for at most 120 s x its slowdown)")
    i.set_defaults(func=cmd_gains_install)
    li = gsub.add_parser("list", help="the gain store's versions; * marks the running one")
    _add_config(li)
    _add_socket(li)
    li.set_defaults(func=cmd_gains_list)
    rb = gsub.add_parser("rollback", help="re-verify and swap back to the previous version")
    _add_config(rb)
    _add_socket(rb)
    rb.set_defaults(func=cmd_gains_rollback)

    for name, text in (
            (CommandName.STATUS, "mode, fault, gains, state and loop figures of the daemon"),
            (CommandName.ARM, "enable the drive at zero torque; balance once x'Px <= 1"),
            (CommandName.STOP, "controlled stop: zero torque, drive disabled, IDLE"),
            (CommandName.RESET, "clear a latched fault (refused while its cause persists)")):
        c = sub.add_parser(name, help=text, description=text)
        _add_config(c)
        _add_socket(c)
        if name == CommandName.STATUS:
            c.add_argument("--json", action="store_true", help="the raw status object")
        c.set_defaults(func=cmd_control)

    r = sub.add_parser(
        "run", help="the control daemon (systemd runs this)",
        description="Configure the drive and encoder, then run the fixed-rate loop until "
                    "SIGTERM/SIGINT, which stops the pendulum under control first.",
    )
    _add_config(r)
    r.add_argument("--gains", type=Path, metavar="K.json",
                   help="install this file at start (default: the store's current version)")
    r.add_argument("--state-dir", type=Path, metavar="DIR", help="default: [paths] state_dir")
    _add_socket(r)
    r.add_argument("--lockstep", action="store_true",
                   help="for tests against `rtctl sim --lockstep`: no clock, no sleeping")
    r.add_argument("--arm", action="store_true", help="arm as soon as the loop runs")
    r.add_argument("--no-realtime", action="store_true",
                   help="do not try SCHED_FIFO, mlockall or cpu_dma_latency")
    r.add_argument("--slowdown", type=float, metavar="F",
                   help="F wall seconds per plant second, with `rtctl sim --slowdown F`: for "
                        "slow VMs (default: [loop] slowdown, 1)")
    r.add_argument("--embedded-sim", action="store_true",
                   help="run the simulated rig in this process on the host-local bus "
                        "(rtctl_local; no rig, no vcan): for trying the daemon and for tests")
    r.set_defaults(func=cmd_run)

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
    _add_config(co)
    co.add_argument("--socket", type=Path, default=None, metavar="PATH",
                    help="the daemon's control socket: if a daemon answers there, commissioning "
                         "refuses to start (default: [paths] control_socket)")
    co.add_argument("--state-dir", type=Path, metavar="DIR", help="default: [paths] state_dir")
    co.add_argument("--yes", action="store_true",
                    help="do not wait for a confirmation that the track is clear (the stick "
                         "step still asks for a person)")
    co.add_argument("--embedded-sim", action="store_true",
                    help="against the simulated rig in this process, in lockstep ([sim] says "
                         "how it is wrong); its hand holds and tilts the stick")
    co.set_defaults(func=cmd_commission)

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
                    "missing. --excite asks the running daemon for a PRBS torque bounded by "
                    "what its gains' certificate leaves; --round-trip does record, identify, "
                    "synth, verify and balance on the embedded simulator.")
    idf.add_argument("recordings", nargs="*", type=Path, metavar="RUN.mcap",
                     help="recordings of balancing runs (rtctl run records every run)")
    _add_config(idf)
    idf.add_argument("-o", "--output", type=Path, metavar="F.toml",
                     help="the config to write (default: identified.toml)")
    idf.add_argument("--plot", type=Path, metavar="F.png",
                     help="the plot to write (default: the output's name, .png)")
    idf.add_argument("--no-plot", action="store_true", help="write no plot")
    idf.add_argument("--cart-mass-kg", type=_positive("kg"), metavar="KG",
                     help="the cart as weighed: the efficiency is then fitted instead")
    idf.add_argument("--excite", action="store_true",
                     help="ask the running daemon (--socket) for a PRBS torque while it "
                          "balances, for --seconds, and say where it is recorded")
    idf.add_argument("--amplitude-Nm", type=_positive("N*m"), metavar="NM",
                     help="with --excite: the PRBS amplitude (default: 0.8 of what the "
                          "running gains allow; more is refused)")
    idf.add_argument("--bit-s", type=_positive("s"), metavar="S",
                     help="with --excite: how long each PRBS level is held (default 0.1 s: "
                          "power up to ~4 Hz around the pendulum's ~1 Hz; longer holds "
                          "move the cart further each way)")
    idf.add_argument("--seconds", type=_positive("s"), metavar="S",
                     help="with --excite or --round-trip: how long to excite (default 60 s)")
    _add_socket(idf)
    idf.add_argument("--round-trip", action="store_true",
                     help="on the embedded simulator: record, identify, synth, verify, "
                          "balance (--config: configs/sim-identify.toml)")
    idf.add_argument("--out-dir", type=Path, metavar="DIR",
                     help="with --round-trip: where its files go (default: "
                          "./identify-round-trip)")
    idf.set_defaults(func=cmd_identify)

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
    _add_zenoh_client(w)
    w.add_argument("--max-rigs", type=_positive_int("rigs"), default=MAX_RIGS, metavar="N",
                   help=f"rows kept at most (default {MAX_RIGS}): a new rig takes the row of "
                        "the one gone longest, else its messages are ignored and counted")
    w.add_argument("--forget-after-s", type=_positive("s"), default=FORGET_AFTER_S,
                   metavar="S", help="a rig gone this long loses its row (default "
                                     f"{FORGET_AFTER_S:g} s)")
    w.set_defaults(func=cmd_watch)
    fx = sub.add_parser(
        "foxglove", help="one rig live in Foxglove: a Foxglove WebSocket server fed from Zenoh",
        description="Follows one rig through the Zenoh router and serves it to Foxglove "
                    "(Open connection, Foxglove WebSocket, ws://HOST:PORT) with the channels "
                    "and schemas of its recordings, so configs/foxglove/rtctl-layout.json "
                    "shows it live: state, command and timing at the loop's rate, the 3D scene "
                    "and its frames (/scene, /tf) at 50 Hz, events, status, gains. Runs on any "
                    "machine that reaches the router; sends nothing to the rig. Exit status 0 "
                    "if anything of the rig was served, 1 if nothing was.")
    fx.add_argument("--rig", default="sim", metavar="NAME",
                    help="the rig to follow ([rig] name; default 'sim', the simulator's)")
    _add_zenoh_client(fx)
    _add_config(fx)
    fx.add_argument("--host", default="127.0.0.1", metavar="ADDR",
                    help="address to serve on (default 127.0.0.1, this machine only; 0.0.0.0 "
                         "for the lab network)")
    fx.add_argument("--port", type=_port, default=8765, metavar="PORT",
                    help="TCP port to serve on (default 8765, Foxglove's; 0: any free one)")
    fx.set_defaults(func=cmd_foxglove)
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
    ro.set_defaults(func=cmd_router)
    pl = sub.add_parser("plot", help="the paper's Figure 4 for a recorded run (PNG)")
    _add_config(pl)
    pl.add_argument("recording", type=Path, metavar="RUN.mcap")
    pl.add_argument("-o", "--output", type=Path, metavar="fig.png")
    pl.set_defaults(func=cmd_plot)
    rec = sub.add_parser("record", help="recordings (MCAP)")
    rsub = rec.add_subparsers(dest="record_command", required=True, metavar="ACTION")
    ri = rsub.add_parser("info", help="duration, topics, message counts, faults")
    ri.add_argument("recording", type=Path, metavar="RUN.mcap")
    ri.set_defaults(func=cmd_record_info)

    b = sub.add_parser(
        "bench", help="performance against this machine's own limit (cyclictest)",
        description="Wake-up jitter of the loop vs cyclictest in the same run, cycle cost, "
                    "reaction latency, top rate, telemetry, synthesis, bus load; writes "
                    "bench-report.json and bench-report.md and prints the table. Goals are "
                    "reported as met / not met with their ratio.")
    b.add_argument("--quick", action="store_true",
                   help="10 s runs (about 2 minutes in all); the full run takes 60 s runs and "
                        "a 10-minute telemetry soak (about 15 minutes)")
    b.add_argument("--seconds", type=_positive("s"), metavar="S",
                   help="plant seconds per timed run instead of --quick's 10 or the full 60")
    b.add_argument("-o", "--output", type=Path, default=Path("bench-report.json"),
                   metavar="FILE.json")
    b.set_defaults(func=cmd_bench)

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
    d.add_argument("--seconds", type=float, default=20.0, help="plant time to run (default 20)")
    d.add_argument("--gains", type=Path, metavar="K.json",
                   help="gain file (default: configs/gains/paper-observer.json, the paper's K* "
                        "with the observer; configs/gains/paper.json is K* with the paper's "
                        "finite differences)")
    d.add_argument("--encoder-noise-counts", type=_positive("counts", zero_ok=True), default=0.0,
                   metavar="SIGMA", help="Gaussian noise on both encoders, 1 sigma in counts "
                                         "(default 0: quantization only)")
    d.add_argument("--realtime", action="store_true",
                   help="the loop on the wall clock at the configured rate, not lockstep")
    d.add_argument("--quiet", action="store_true", help="no live status line")
    d.add_argument("--master-stall", type=_timing_fault("stall"), action="append", default=[],
                   metavar="AT_S:PERIODS",
                   help="lockstep only, repeatable: the loop misses PERIODS SYNC periods from "
                        "plant time AT_S s (a stalled process), the plant running on with the "
                        "torque held, e.g. 2.0:3")
    d.add_argument("--late-cycle", type=_timing_fault("late"), action="append", default=[],
                   metavar="AT_S:FRACTION",
                   help="lockstep only, repeatable: the SYNC due at AT_S s goes out FRACTION "
                        "(0..1) of a period late, e.g. 2.0:0.6")
    d.set_defaults(func=cmd_demo)

    m = sub.add_parser(
        "sim", help="run the simulated rig (CiA 402 drive + CiA 406 encoder) on a CAN bus",
        description="The paper's pendulum physics behind simulated CANopen devices, until "
                    "SIGINT/SIGTERM. Faults come from --scenario (TOML [[step]] tables) or "
                    "--fault FAULT@AT_S[:name=value,...], e.g. drop@2.0:node=encoder,count=3. "
                    f"Faults: {', '.join(Fault)} (catch: the stick put back at x0 and "
                    "held; derate:torque_Nm=T: the drive's own torque limit falls to T N*m, "
                    "below 0x6072, as its I2t protection does).",
    )
    m.add_argument("--config", type=Path, default=None, metavar="F",
                   help="simulated rig config TOML (default: configs/sim.toml)")
    m.add_argument("--interface", help="python-can interface (default: config [bus])")
    m.add_argument("--channel", help="CAN channel, e.g. vcan0 (default: config [bus])")
    m.add_argument("--scenario", type=Path, metavar="F", help="fault scenario TOML")
    m.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="a fault step FAULT@AT_S[:name=value,...]; repeatable")
    m.add_argument("--faults-from-stdin", action="store_true",
                   help="also take steps from stdin while running, one per line: "
                        "FAULT[:name=value,...] now, or FAULT@AT_S[:...]")
    m.add_argument("--lockstep", action="store_true",
                   help="advance one loop period per SYNC instead of following the wall clock")
    m.add_argument("--rate", type=float, metavar="HZ",
                   help="loop rate the lockstep period and physics thread use (default: config)")
    m.add_argument("--slowdown", type=float, metavar="F",
                   help="stretch simulated time: F wall seconds per plant second, with "
                        "`rtctl run --slowdown F`: for slow VMs (default: [loop] slowdown, 1)")
    m.add_argument("--seconds", type=float, metavar="S",
                   help="stop after S seconds of simulated time (default: run until signalled)")
    m.set_defaults(func=cmd_sim)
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
