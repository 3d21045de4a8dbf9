#!/usr/bin/env python3
"""`rtctl identify --round-trip` over a family of simulated rigs (rtctl/sim/family.py):
for each seed a rig drawn from the family's ranges, the whole round trip on it, and a
table of what came of it: recovered, refused or missed, and by parameter.

    tools/identify_family.py --seeds 30 --jobs 2 --out-dir family

A draw is recovered when identification accepted it, every interval holds its truth at
+/-10 % or better (or a friction's is worth under 1 % of the paper's deadzone's force:
rtctl/sim/family.py `too_wide`), and the gain designed over them verified and balanced 20 s from the
paper's x0; identified when so but a later step failed (which, and why). It is refused
when identification said what the data lack; missed when an interval misses the truth
(the one outcome that must never happen). Each seed's output is in OUT/seed-N/log.txt.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from rtctl.apps.round_trip import round_trip
from rtctl.runtime.excitation import CART_SPEED_MPS
from rtctl.sim.family import draw, too_wide

SHOWN = ("cart_mass_kg", "stick_mass_kg", "stick_half_length_m", "deadzone_Nm",
         "coulomb_friction_N", "viscous_friction_N_per_mps")


@dataclass
class Row:
    seed: int
    rig: str
    outcome: str  # recovered, refused, missed, or the step that failed
    cells: dict[str, str]  # per parameter: "error% / half-width%", "!" when it missed
    why: str = ""


def one(seed: int, out: Path, seconds: float) -> Row:
    rig = draw(seed)
    where = out / f"seed-{seed}"
    where.mkdir(parents=True, exist_ok=True)
    config = rig.write_config(where / "rig.toml")
    with open(where / "log.txt", "w") as log, contextlib.redirect_stdout(log):
        done = round_trip(config, where, seconds)
    cells = {}
    if done.identification is not None:
        for name in SHOWN:
            e, true = done.identification.estimates[name], getattr(done.truth, name)
            half = (e.high - e.low) / 2
            err = f"{(e.value - true) / true:+.1%}" if true else f"{e.value:+.2g}"
            rel = f"{half / abs(e.value):.1%}" if e.value else f"{half:.2g}"
            cells[name] = f"{err} ±{rel}" + (" MISSED" if name in done.missed else "")
    wide = (too_wide(done.identification, CART_SPEED_MPS) if done.identification is not None
            else [])
    if done.missed:
        outcome = "missed"
    elif done.refused:
        outcome = "refused"
    elif done.identification is None:
        outcome = "record failed"
    elif wide:
        outcome = "wide"  # accepted, but an interval wider than +/-10 %
    elif done.ok:
        outcome = "recovered"
    else:
        outcome = "identified, " + next(step for step, ok in (
            ("synth", done.synthesized), ("verify", done.verified), ("balance", False))
            if not ok) + " failed"
    why = (done.refused.split(":")[0] if done.refused else
           "wider than promised: " + ", ".join(wide) if wide else done.stopped)
    return Row(seed, rig.describe().split(": ", 1)[1], outcome, cells, why)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=30, help="how many rigs (default 30)")
    ap.add_argument("--first", type=int, default=0, help="the first seed (default 0)")
    ap.add_argument("--jobs", type=int, default=2, help="round trips at once (default 2)")
    ap.add_argument("--seconds", type=float, default=60.0,
                    help="excitation per round trip, s of plant time (default 60)")
    ap.add_argument("--out-dir", type=Path, default=Path("identify-family"))
    args = ap.parse_args()
    seeds = range(args.first, args.first + args.seeds)
    with ProcessPoolExecutor(args.jobs) as pool:
        rows = list(pool.map(one, seeds, [args.out_dir] * len(seeds),
                             [args.seconds] * len(seeds)))
    header = ["seed", "outcome", *(n.rsplit("_", 1)[0] for n in SHOWN)]
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for r in rows:
        print(f"| {r.seed} | {r.outcome} | "
              + " | ".join(r.cells.get(n, "") for n in SHOWN) + " |")
    counts = {o: sum(r.outcome == o for r in rows) for o in ("recovered", "refused", "missed",
                                                               "wide")}
    identified = [r for r in rows if r.outcome.startswith("identified")]
    print(f"\n{len(rows)} rigs: {counts['recovered']} recovered (identified to +/-10 %, the "
          f"redesign verified and balanced), {len(identified)} identified to +/-10 % but not "
          f"redesigned ({', '.join(sorted({r.outcome for r in identified})) or 'none'}), "
          f"{counts['refused']} refused, {counts['missed']} missed, {counts['wide']} accepted "
          "wider than +/-10 % (beyond a negligible friction)")
    print("cells: estimate's error against the truth, the interval's half-width (±3 sigma), "
          "both relative (absolute where the truth is 0)")
    for r in rows:
        print(f"  seed {r.seed}: {r.rig}" + (f" -- {r.why}" if r.why else ""))
    return 0 if counts["missed"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
