"""`rtctl …` sub-commands: parse the arguments, call the library, print the result."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from rtctl import __version__, gains
from rtctl.config import DEFAULT_CONFIG, load_config
from rtctl.design import checks_record, design_record, format_judgement, judge, load_synth
from rtctl.errors import RtctlError
from rtctl.plant import polytope


def _floats(text: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated numbers, got {text!r}") from None


def _add_config(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, default=None, metavar="F",
                   help=f"rig config TOML (default: {DEFAULT_CONFIG})")


def cmd_gains_synth(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    model = polytope(cfg.plant, cfg.platform)
    synth = load_synth()
    weights = args.weights or [cfg.design.weight_tau_inv, cfg.design.weight_Y]
    if len(weights) != 2:
        raise SystemExit("rtctl gains synth: --weights takes two numbers: w_tau_inv,w_Y")
    opts = synth.SynthOptions(
        gamma0=args.gamma0 if args.gamma0 is not None else cfg.design.gamma0,
        weight_tau_inv=weights[0], weight_Y=weights[1], track=not args.no_track,
        torque_limit_Nm=args.torque_limit, margin=cfg.design.lmi_margin, solver=args.solver,
    )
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
    )
    rate = cfg.control.rate_hz
    j = judge(model, gain, rate, cfg.control.torque_limit_Nm, cfg.design.lmi_margin / 10)
    if not j.report.passed:
        print(format_judgement(j))
        print(f"rtctl gains synth: the solver said {d.status} but the certificate does not hold;"
              f" {args.output} not written", file=sys.stderr)
        return 1
    gain.checks = checks_record(j)
    sha = gains.save(gain, args.output)
    print(f"certified at {rate:g} Hz (minimum safe rate {j.report.min_stable_rate_hz:.0f} Hz, "
          f"disturbance margin {j.alpha:.3f}); wrote {args.output} (sha256 {sha[:12]})")
    return 0


def cmd_gains_verify(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    model = polytope(cfg.plant, cfg.platform)
    gain = gains.load(args.file)
    rate = args.rate if args.rate is not None else cfg.control.rate_hz
    torque = args.torque_limit if args.torque_limit is not None else cfg.control.torque_limit_Nm
    print(f"{args.file}: {gain.id}  K = " + str(np.round(gain.K, 4).tolist()))
    j = judge(model, gain, rate, torque, cfg.design.lmi_margin / 10, with_margin=not args.no_margin)
    print(format_judgement(j))
    return 0 if j.report.passed else 1


def cmd_sim(args: argparse.Namespace) -> int:
    from rtctl.sim.service import run_simulator

    return run_simulator(args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rtctl",
        description="Real-time control of an inverted pendulum on a Stewart platform "
                    "(Hsu & Fong 2002): gain design and certification.",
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
    s.add_argument("--weights", type=_floats, metavar="W_TAU,W_Y",
                   help="objective weights of tau_inv and ||Y|| (default from config: 50,1)")
    s.add_argument("--gamma0", type=float, help="bound on the ultimate set's major semi-axis, m")
    s.add_argument("--free-disturbance", action="store_true",
                   help="problem (15): the disturbance bounds become decision variables")
    s.add_argument("--torque-limit", type=float, metavar="N_M",
                   help="also require |Kx| <= N_M (N*m) on the certified set")
    s.add_argument("--no-track", action="store_true",
                   help="drop the track constraint (32): Theorem 1 alone")
    s.add_argument("--solver", default="CLARABEL", choices=["CLARABEL", "SCS"])
    s.add_argument("--name", default="synthesized", help="name stored in the gain file")
    s.set_defaults(func=cmd_gains_synth)

    v = gsub.add_parser(
        "verify", help="check a K.json: LMI certificate, discrete loop at the rate, track",
        description="Exit status 0 only if every check passes. A file with a bare K gets the best "
                    "certificate a solver finds for that fixed K.",
    )
    _add_config(v)
    v.add_argument("file", type=Path, metavar="K.json")
    v.add_argument("--rate", type=float, metavar="HZ", help="loop rate to check (default: config)")
    v.add_argument("--torque-limit", type=float, metavar="N_M",
                   help="torque limit to report saturation against (default: config)")
    v.add_argument("--no-margin", action="store_true",
                   help="skip the disturbance-margin solve")
    v.set_defaults(func=cmd_gains_verify)

    m = sub.add_parser(
        "sim", help="run the simulated rig (CiA 402 drive + CiA 406 encoder) on a CAN bus",
        description="The paper's pendulum physics behind simulated CANopen devices, until "
                    "SIGINT/SIGTERM. Faults come from --scenario (TOML [[step]] tables) or "
                    "--fault FAULT@AT_S[:name=value,...], e.g. drop@2.0:node=encoder,count=3. "
                    "Faults: drop, freeze, jump, delay, drive_fault, drive_silent, bus_silence, "
                    "platform_scale, parameter.",
    )
    m.add_argument("--config", type=Path, default=None, metavar="F",
                   help="simulated rig config TOML (default: configs/sim.toml)")
    m.add_argument("--interface", help="python-can interface (default: config [bus])")
    m.add_argument("--channel", help="CAN channel, e.g. vcan0 (default: config [bus])")
    m.add_argument("--scenario", type=Path, metavar="F", help="fault scenario TOML")
    m.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="a fault step FAULT@AT_S[:name=value,...]; repeatable")
    m.add_argument("--lockstep", action="store_true",
                   help="advance one loop period per SYNC instead of following the wall clock")
    m.add_argument("--rate", type=float, metavar="HZ",
                   help="loop rate the lockstep period and physics thread use (default: config)")
    m.add_argument("--slowdown", type=float, default=1.0, metavar="F",
                   help="stretch simulated time: F wall seconds per plant second (slow VMs)")
    m.add_argument("--seconds", type=float, metavar="S",
                   help="stop after S seconds of simulated time (default: run until signalled)")
    m.set_defaults(func=cmd_sim)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except RtctlError as exc:
        print(f"rtctl: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
