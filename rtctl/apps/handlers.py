"""What each `rtctl …` sub-command does: read its arguments, call the library, print the
result, return the exit status. The parser that routes to them is `rtctl/apps/cli.py`.

Each handler imports what it needs when it runs: `rtctl status` or `rtctl arm` on a
small lab PC (or in the HIL suite's slow VM) should not wait for numpy and scipy.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shlex
import sys
from pathlib import Path

from rtctl.config import load_config
from rtctl.errors import ExitStatus
from rtctl.runtime import control
from rtctl.runtime.commands import CommandName
from rtctl.telemetry.keyspace import ROUTER_ENDPOINT


def cmd_gains_synth(args: argparse.Namespace) -> int:
    from rtctl.design import gains
    from rtctl.design.workflow import format_judgement, synth_for_rig

    cfg = load_config(args.config)
    s = synth_for_rig(cfg, args.name, args.estimator, gamma0=args.gamma0,
                      weights=args.weights, track=not args.no_track,
                      torque_limit_Nm=args.torque_limit, solver=args.solver,
                      free_disturbance=args.free_disturbance)
    print("\n".join(s.lines))
    if not s.passed:
        print(format_judgement(s.judgement))
        failed = "; ".join(c.name for c in s.judgement.report.failed())
        print(f"rtctl gains synth: the solver said {s.design.status}, but the result fails: "
              f"{failed}; {args.output} not written", file=sys.stderr)
        return ExitStatus.FAILED
    sha = gains.save(s.gain, args.output)
    j = s.judgement
    print(f"certified at {cfg.control.rate_hz:g} Hz with the {args.estimator} estimator "
          f"(minimum safe rate {j.report.min_stable_rate_hz:.0f} Hz, disturbance margin "
          f"{j.alpha:.3f}, sampled {j.report.sampled_margin:.2f}); wrote {args.output} "
          f"(sha256 {sha[:12]})")
    return ExitStatus.OK


def cmd_gains_verify(args: argparse.Namespace) -> int:
    import numpy as np

    from rtctl.design import gains
    from rtctl.design.gain_text import read_stream
    from rtctl.design.plant import rig_polytope
    from rtctl.design.workflow import estimator_for, format_judgement, verdict, verify_for_rig

    cfg = load_config(args.config)
    source = str(args.file)
    gain = (gains.parse(read_stream(sys.stdin.buffer), "<stdin>") if source == "-"
            else gains.load(args.file))
    rate = args.rate if args.rate is not None else cfg.control.rate_hz
    est = estimator_for(gain, cfg)
    if not args.json:
        print(f"{source}: {gain.id}  K = " + str(np.round(gain.K, 4).tolist()))
        print(f"estimator: {est.describe()}"
              + ("" if gain.estimator is not None else " (from the config: the file names none)"))
    j = verify_for_rig(cfg, rig_polytope(cfg), gain, rate, args.torque_limit,
                       with_margin=not args.no_margin, min_rate=not args.no_min_rate)
    if args.json:
        print(json.dumps(verdict(j)))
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
    """`arguments.add_zenoh_client`'s options: (login, root CA PEM); None (said) if they do not go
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
