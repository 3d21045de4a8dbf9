#!/usr/bin/env python3
"""Print the paper's published numbers beside ours (Hsu & Fong 2002, section 4.2).

Eq. (30), K*, P*, eps*, tau_inv*, the objective of problem (33) for both solutions,
whether the paper's K* passes our certificate, and the lowest safe loop rate of each K.
Needs the synth extra: pip install -e '.[synth]'.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from rtctl.config import load_config
from rtctl.design import certify, gains, synth
from rtctl.design.plant import polytope

PAPER_EQ30 = [
    np.array([[0, 1, 0, 0, 0, 0, 0], [0, 0, -0.606, 0, 48.33, 48.33, 1],
              [0, 0, 0, 1, 0, 0, 0], [0, 0, 48.96, 0, -226.56, -226.56, 0]]),
    np.array([[0, 1, 0, 0, 0, 0, 0], [0, 0, -0.6, 0, 48.33, 48.33, 1],
              [0, 0, 0, 1, 0, 0, 0], [0, 0, 48.57, 0, -226.56, -226.56, 0]]),
]
PAPER_GAINS = Path(__file__).resolve().parent.parent / "configs" / "gains" / "paper.json"


def fmt(a: np.ndarray, digits: int = 3) -> str:
    return np.array2string(np.asarray(a), precision=digits, suppress_small=True,
                           max_line_width=120)


def main() -> int:
    cfg = load_config()
    model = polytope(cfg.plant, cfg.platform)
    opts = synth.SynthOptions(gamma0=cfg.design.gamma0, weight_tau_inv=cfg.design.weight_tau_inv,
                              weight_Y=cfg.design.weight_Y, margin=cfg.design.lmi_margin)
    print("== eq. (30): [A Bu Bw] at the two vertices (paper | ours)")
    for j, paper in enumerate(PAPER_EQ30):
        ours = np.hstack([model.A[j], model.Bu[j], model.Bw[j]])
        print(f"vertex {j + 1}, zdd_p = {model.zdd_vertices_mps2[j]:+.4f} m/s^2")
        print(fmt(paper, 3))
        print(fmt(ours, 3))
        gap = np.max(np.abs(ours - paper))
        print(f"  max |ours - paper| = {gap:.4f} (the paper prints 1 to 3 decimals)")

    paper = gains.load(PAPER_GAINS)
    ours = synth.synthesize(model, opts)
    k_fixed = synth.certificate_for_gain(model, paper.K, opts)

    def objective(K: np.ndarray, P: np.ndarray, tau_inv: float) -> float:
        Y = K @ np.linalg.inv(P)
        return opts.weight_tau_inv * tau_inv + opts.weight_Y * float(np.linalg.norm(Y, 2))

    print("\n== problem (33), gamma0 = 20, weights 50 and 1 (paper | ours)")
    print(f"K       {fmt(paper.K, 2)} | {fmt(ours.K, 2)}")
    print(f"tau_inv {paper.cert.tau_inv:<24} | {ours.cert.tau_inv:.4f}")
    print(f"eps     {paper.cert.eps:<24} | {ours.cert.eps:.4f}")
    print(f"objective {objective(paper.K, paper.cert.P, paper.cert.tau_inv):<22.2f} | "
          f"{ours.objective:.2f}   ({ours.solver} {ours.status}, {ours.wall_s:.3f} s)")
    print("P* (paper):")
    print(fmt(paper.cert.P, 2))
    print("P (ours):")
    print(fmt(ours.cert.P, 2))

    print("\n== the paper's K* against our certificate")
    printed = certify.certificate_checks(model, paper.K, paper.cert, tol=0.0)
    worst = max(printed, key=lambda c: c.value)
    print(f"published P*, eps*, tau_inv* as printed: worst check {worst.name}, value "
          f"{worst.value:+.2e} ({'holds' if worst.value < 0 else 'violated'} as printed)")
    allowed = certify.certificate_checks(model, paper.K, paper.cert, tol=0.0,
                                         rounding=paper.rounding)
    print("within the first-order effect of its printed rounding: "
          + ("all checks hold" if all(c.passed for c in allowed) else "refuted"))
    fixed_checks = certify.certificate_checks(model, paper.K, k_fixed.cert)
    print(f"a certificate searched for K* as printed: tau_inv = {k_fixed.cert.tau_inv:.4f}, "
          f"eps = {k_fixed.cert.eps:.4f} ({k_fixed.status}); numpy re-check: "
          + ("all checks hold" if all(c.passed for c in fixed_checks) else "FAILS"))
    print(fmt(k_fixed.cert.P, 2))

    print("\n== lowest safe loop rate (ZOH, finite-difference velocities, one-cycle delay)")
    for name, K in (("paper K*", paper.K), ("our K", ours.K)):
        rate = certify.min_stable_rate(model, K, lambda rate_hz: certify.PAPER_ESTIMATOR)
        alpha = synth.disturbance_margin(model, K=K, opts=opts).alpha
        sat = certify.saturation(K, paper.cert.P if name == "paper K*" else ours.cert.P)[0]
        print(f"{name:9} min safe rate {rate:6.0f} Hz   disturbance margin alpha {alpha:.3f}   "
              f"max |Kx| on x'Px<=1 {sat:.2f} N*m")
    return 0


if __name__ == "__main__":
    sys.exit(main())
