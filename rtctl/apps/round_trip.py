"""`rtctl identify --round-trip`: record → identify → synth → verify → balance, in one go.

On the embedded simulator, whose [sim] makes the plant other than [plant] says
(configs/sim-identify.toml): a run balanced by the paper's K* with a bounded excitation
added (a cart reference and a PRBS torque), recorded; the parameters identified from that
recording and compared with the simulator's truth; a gain designed over their intervals
and verified; then that gain balancing the simulated plant for 20 s from the paper's x0,
the platform moving (the daemon verifies it against the identified plant).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from rtctl.apps.demo import balance
from rtctl.config import PlantParams, configs_dir, load_config
from rtctl.design.identify import PARAMETERS, Identification, IdentificationError
from rtctl.errors import RtctlError
from rtctl.sim.simulator import true_plant

ROUND_TRIP_CONFIG = configs_dir() / "sim-identify.toml"
SETTLE_S = 3.0  # the release from x0 before the excitation starts
BALANCE_S = 20.0


@dataclass
class RoundTrip:
    """What one round trip found, step by step (a step not reached stays False or None)."""

    truth: PlantParams
    recorded: bool = False
    identification: Identification | None = None
    refused: str = ""  # identification's reason, when it refused
    missed: list[str] = field(default_factory=list)  # estimates whose interval misses the truth
    stopped: str = ""  # why a later step stopped it
    synthesized: bool = False
    verified: bool = False
    balanced: bool = False

    @property
    def ok(self) -> bool:
        return self.balanced and not self.missed


def round_trip(config: Path | None, out_dir: Path, seconds: float) -> RoundTrip:
    """Record, identify, synth, verify, balance on the embedded simulator of `config`,
    printing each step; stops at the first step that fails."""
    from rtctl.apps.identify import identify_files
    from rtctl.design import gains
    from rtctl.design.workflow import format_judgement, synth_for_rig, verify_for_rig

    config = config or ROUND_TRIP_CONFIG
    cfg = load_config(config)
    out_dir.mkdir(parents=True, exist_ok=True)
    identified, gain, png = (out_dir / "identified.toml", out_dir / "K-identified.json",
                             out_dir / "identified.png")
    result = RoundTrip(truth=true_plant(cfg))

    print(f"== 1/5 record: {seconds:g} s of excitation on the simulated {cfg.rig.name} rig "
          f"({config}), balanced by the paper's K*")
    run = balance(SETTLE_S + seconds + 0.5, None, quiet=True, silent=True, config=config,
                  record_dir=out_dir / "recordings",
                  excite={"seconds": seconds, "delay_s": SETTLE_S})
    print("\n".join(run.lines(run.tau_inv)[:4] + run.lines(run.tau_inv)[-1:]))
    if not (run.balanced and run.recording and run.excitation
            and run.excitation["ended"].startswith("done")):
        print(f"round trip: the recording run failed ({run.excitation}); stopped")
        return result
    result.recorded = True
    print(f"recording: {run.recording}")

    print("== 2/5 identify")
    try:
        ident = identify_files([Path(run.recording)], cfg, identified, png)
    except IdentificationError as exc:
        result.refused = str(exc)
        print(f"round trip: {exc}")
        return result
    result.identification = ident
    print("against the simulator's truth:")
    for name, e in ident.estimates.items():
        true = getattr(result.truth, name)
        inside = e.held or e.low <= true <= e.high
        if not inside:
            result.missed.append(name)
        err = f"{(e.value - true) / true:+.2%}" if true else f"{e.value - true:+.3g}"
        print(f"  {name:<27} true {true:<9.5g} {PARAMETERS[name][0]:<8} estimate off by {err}"
              + (" (held)" if e.held else "" if inside else "  OUTSIDE its interval"))

    print(f"== 3/5 synth over the identified intervals: {identified}")
    rig = load_config(identified)
    # The torque limit as a constraint: with twice the deadzone, (33) alone asks for more.
    try:
        s = synth_for_rig(rig, "identified", torque_limit_Nm=cfg.control.torque_limit_Nm)
    except RtctlError as exc:
        result.stopped = f"no design over the identified intervals: {exc}"
        print(f"round trip: {result.stopped}; stopped")
        return result
    print("\n".join(s.lines))
    if not s.passed:
        print(format_judgement(s.judgement, every_check=False))
        result.stopped = "the design fails its checks: " + "; ".join(
            c.name for c in s.judgement.report.failed())
        print(f"round trip: {result.stopped}; stopped")
        return result
    sha = gains.save(s.gain, gain)
    print(f"wrote {gain} (sha256 {sha[:12]})")
    result.synthesized = True

    print(f"== 4/5 verify {gain} against {identified}")
    j = verify_for_rig(rig, s.model, gains.load(gain))
    print(format_judgement(j, every_check=False))
    if not j.report.passed:
        result.stopped = "the design fails verification"
        return result
    result.verified = True

    print(f"== 5/5 balance: {gain} on the simulated plant, {BALANCE_S:g} s from the paper's x0,"
          " the platform moving")
    # The daemon verifies the gain against the identified plant, as on a rig whose config
    # took the identified [plant] and [plant_intervals]; the simulator runs the truth.
    try:
        final = balance(BALANCE_S, gain, quiet=True, silent=True, config=config, record=False,
                        sim_changes={"platform_scale": 1.0}, design_config=identified)
    except RtctlError as exc:
        result.stopped = f"the daemon refused to balance with {gain}: {exc}"
        print(f"round trip: {result.stopped}")
        return result
    print("\n".join(final.lines(final.tau_inv)[:4] + final.lines(final.tau_inv)[-1:]))
    result.balanced = final.balanced and final.seconds >= 0.95 * BALANCE_S
    print("round trip: " + ("BALANCED" if result.balanced else "NOT BALANCED")
          + (f" ({', '.join(result.missed)}: the interval missed the truth)"
             if result.missed else ""))
    return result
