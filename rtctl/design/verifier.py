"""The daemon's verifier process: a gain file on stdin judged on the rig at the daemon's
rate, its verdict (`workflow.verdict`) as one JSON line on stdout.

    python -m rtctl.design.verifier --rate HZ --torque-limit N_M [--config F] < K.json

A process of its own, so that seconds of numpy never share the loop's interpreter; the
daemon starts it SCHED_OTHER at nice 10 with one BLAS thread. The disturbance margin and
the lowest-safe-rate scan are left out: an install needs this rate only. A file or config
that cannot be read is one line on stderr and its exit status (rtctl.errors).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from rtctl.config import load_config
from rtctl.design import gains
from rtctl.design.gain_text import read_stream
from rtctl.design.plant import rig_polytope
from rtctl.design.workflow import verdict, verify_for_rig
from rtctl.errors import USER_ERRORS, ExitStatus, exit_status_of


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m rtctl.design.verifier")
    p.add_argument("--rate", type=float, required=True, metavar="HZ")
    p.add_argument("--torque-limit", type=float, required=True, metavar="N_M")
    p.add_argument("--config", type=Path, metavar="F")
    args = p.parse_args(argv)
    try:
        cfg = load_config(args.config)
        gain = gains.parse(read_stream(sys.stdin.buffer), "<stdin>")
        j = verify_for_rig(cfg, rig_polytope(cfg), gain, args.rate, args.torque_limit,
                           with_margin=False, min_rate=False)
    except USER_ERRORS as exc:
        print(f"rtctl verifier: {exc}", file=sys.stderr)
        return exit_status_of(exc)
    print(json.dumps(verdict(j)))
    return ExitStatus.OK if j.report.passed else ExitStatus.FAILED


if __name__ == "__main__":
    sys.exit(main())
