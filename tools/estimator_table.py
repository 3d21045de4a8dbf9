#!/usr/bin/env python3
"""The README's estimator table: the paper's K* with each estimator, under encoder noise.

Each row is one lockstep run of `rtctl demo`'s scenario (the paper's x0 and platform motion,
20 s of plant time) on the embedded simulator, with Gaussian noise of sigma counts on both
encoders; the estimator is given to K* as `rtctl gains estimator` gives it, from the sim
config's [estimator]. Prints a Markdown table. The noise is seeded, but each run's end is
polled on the wall clock, so the figures move in their third digit between runs.

    python3 tools/estimator_table.py            # ~3 min on 2 cores
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
from pathlib import Path

from rtctl.apps.demo import PAPER_GAINS, balance
from rtctl.config import EstimatorKind, load_config
from rtctl.design import gains
from rtctl.design.plant import polytope
from rtctl.design.workflow import with_estimator
from rtctl.sim.service import SIM_CONFIG

NOISE_COUNTS = (0.0, 1.0, 2.0, 4.0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="plant time per run (s)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)
    cfg = load_config(SIM_CONFIG)
    model = polytope(cfg.plant, cfg.platform)
    paper = gains.load(PAPER_GAINS)
    work = Path(tempfile.mkdtemp(prefix="rtctl-estimators-"))
    print("| estimator | noise (counts, 1 sigma) | torque RMS (N*m) | max abs x_c (m) | "
          "true state in x'Px <= tau_inv from (s) | estimate in it from (s) | "
          "lowest safe rate (Hz) | outcome |")
    print("|---|---|---|---|---|---|---|---|")
    for kind in (EstimatorKind.FINITE_DIFFERENCE, EstimatorKind.FILTERED,
                 EstimatorKind.OBSERVER):
        gain, judged = with_estimator(cfg, model, paper, kind)
        if not judged.report.passed:
            print(f"{kind}: K* fails with this estimator; no runs", file=sys.stderr)
            return 1
        path = work / f"{kind}.json"
        gains.save(gain, path)
        rate = judged.report.min_stable_rate_hz
        for noise in NOISE_COUNTS:
            s = balance(args.seconds, path, encoder_noise_counts=noise, record=False,
                        silent=True)
            # A fault's event reads "mode A -> FAULT (CAUSE: text)": its cause's name.
            causes = [f.split("(", 1)[-1].split(":", 1)[0] for f in s.faults]
            outcome = (f"balanced {s.seconds:.1f} s" if s.balanced else
                       f"FAULT {', '.join(causes) or 'none'} after {s.seconds:.2f} s"
                       + (", END-STOP HIT" if s.crashed else "")
                       + (", FELL" if s.fallen else ""))
            print(f"| {kind} | {noise:g} | {s.torque_rms_Nm:.3f} | {s.max_abs_xc_m:.4f} | "
                  f"{_when(s.entered_ultimate_bound_s)} | "
                  f"{_when(s.estimate_entered_ultimate_bound_s)} | {rate:.0f} | {outcome} |",
                  flush=True)
    return 0


def _when(t: float | None) -> str:
    return "never" if t is None else f"{t:.2f}"


if __name__ == "__main__":
    sys.exit(main())
