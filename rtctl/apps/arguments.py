"""The CLI's argument types (each refusing what it cannot use, naming the unit) and the
options several sub-commands share, declared once."""

from __future__ import annotations

import argparse
import math
import re
from pathlib import Path

from rtctl.config import DEFAULT_CONFIG, RIG_NAME, EstimatorKind
from rtctl.telemetry.keyspace import ROUTER_ENDPOINT


def weights(text: str) -> list[float]:
    try:
        weights = [float(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected two comma-separated numbers w_tau_inv,w_Y, got {text!r}") from None
    if len(weights) != 2 or not all(math.isfinite(w) and w >= 0 for w in weights):
        raise argparse.ArgumentTypeError(
            f"expected two finite numbers >= 0, w_tau_inv,w_Y, got {text!r}")
    return weights


def positive(unit: str, zero_ok: bool = False):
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


def positive_int(unit: str, top: int = 100_000):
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


def rig_name(text: str) -> str:
    """An argparse type: a [rig] name, one Zenoh key chunk (so never a wildcard that would
    follow every rig as one)."""
    if not re.fullmatch(RIG_NAME, text):
        raise argparse.ArgumentTypeError(f"a rig's name is 1 to 64 letters, digits, '-' or "
                                         f"'_' ([rig] name), got {text!r}")
    return text


def port(text: str) -> int:
    """An argparse type: a TCP port, 0 (any free one) to 65535."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a TCP port number, got {text!r}") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"a TCP port is 0..65535, got {text!r}")
    return value


def timing_fault(kind: str):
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


def install_timeout(text: str) -> float:
    """--timeout-s: > 0 and no further ahead than the daemon takes a deadline."""
    from rtctl.runtime.control import MAX_DEADLINE_S

    value = positive("s")(text)
    if value > MAX_DEADLINE_S:
        raise argparse.ArgumentTypeError(f"at most {MAX_DEADLINE_S:g} s (the daemon refuses a "
                                         f"deadline further ahead), got {text!r}")
    return value


def add_socket(p: argparse.ArgumentParser,
               what: str = "the daemon's control socket") -> None:
    p.add_argument("--socket", type=Path, default=None, metavar="PATH",
                   help=f"{what} (default: [paths] control_socket)")


def add_state_dir(p: argparse.ArgumentParser, when: str = "") -> None:
    p.add_argument("--state-dir", type=Path, metavar="DIR",
                   help=f"{when}the state directory (default: [paths] state_dir)")


def add_lockstep(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--lockstep", action="store_true", help=f"{what}: no clock, no sleeping")


def slowdown(text: str) -> float:
    """--slowdown: wall seconds per plant second, >= 1 (a rig never runs faster than life)."""
    value = positive("wall s per plant s")(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1 wall s per plant s, got {text!r}")
    return value


def add_slowdown(p: argparse.ArgumentParser, other: str) -> None:
    p.add_argument("--slowdown", type=slowdown, metavar="F",
                   help=f"F wall seconds per plant second (>= 1), with `{other} --slowdown F`: "
                        "for slow VMs (default: [loop] slowdown, 1)")


def add_embedded_sim(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--embedded-sim", action="store_true", help=what)


def add_estimator(p: argparse.ArgumentParser) -> None:
    p.add_argument("--estimator", default="observer", choices=[str(k) for k in EstimatorKind],
                   help="the estimator stored with K and certified with it: observer (a "
                        "steady-state Kalman filter at the config's rate, from [estimator]'s "
                        "noise; the default), filtered ([estimator] cutoff_hz) or "
                        "finite_difference (the paper's)")


def add_zenoh_client(p: argparse.ArgumentParser) -> None:
    """How a command reaches the rigs' Zenoh router, and for how long it stays."""
    p.add_argument("--connect", default=ROUTER_ENDPOINT, metavar="tcp/HOST:PORT",
                   help=f"the Zenoh router (default {ROUTER_ENDPOINT}: `rtctl router` here)")
    p.add_argument("--seconds", type=positive("s"), metavar="S", help="stop after S seconds")
    p.add_argument("--user", metavar="NAME",
                   help="log in to a router started with --credentials as this user")
    p.add_argument("--password-file", type=Path, metavar="FILE",
                   help="with --user: the file whose first line is its password")
    p.add_argument("--tls-root-ca", type=Path, metavar="PEM",
                   help="for --connect tls/HOST:PORT: the certificate that signed the "
                        "router's")


def add_config(p: argparse.ArgumentParser, default: str = str(DEFAULT_CONFIG)) -> None:
    p.add_argument("--config", type=Path, default=None, metavar="F",
                   help=f"rig config TOML (default: {default})")
