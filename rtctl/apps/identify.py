"""`rtctl identify`: recordings → the rig's parameters → a config to design for it.

RUN.mcap files in, their RUNNING stretches fitted (rtctl/design/identify.py), the estimates
with their intervals printed, a config written ([plant] the estimates, [plant_intervals]
the intervals) and a PNG of the measured state against the model's prediction (skipped,
and said, without matplotlib). `--excite` asks a running daemon for a bounded excitation
to record (a cart reference and a PRBS); `--round-trip` does it all on the embedded
simulator: record → identify → synth → verify → balance.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import math
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from rtctl.config import INTERVAL_KEYS, MAX_CONFIG_BYTES, RigConfig, load_config
from rtctl.design.identify import (
    PREDICTION_S,
    Identification,
    IdentificationError,
    Segment,
    identify,
    predict,
)
from rtctl.design.workflow import encoder_counts
from rtctl.errors import ExitStatus, UnavailableError
from rtctl.files import read_bounded
from rtctl.telemetry.recorder import RecordingError, read_recording

MIN_SEGMENT_S = 1.0  # shorter RUNNING stretches are dropped: the filter's ends eat them
# The cycles before a trip are its lead-up (the motion that tripped it), not the model's.
FAULT_LEAD_S = 0.2
# Keys that hold a path relative to their config file: absolute in the written config.
PATH_KEYS = (("telemetry", "zenoh_config"), ("drive", "eds"), ("encoder", "eds"))
NOT_COPIED = ("plant", "plant_intervals", "sim")  # [sim] is the simulator's, not the rig's
POLYTOPE_LMI_MARGIN = 1e-5  # [design] lmi_margin of the written config, at least


# The fields identification reads, by topic: a recording without one is refused naming it.
NEEDS = {"/state": ("seq", "mode", "x_c_measured_m", "theta_measured_rad"),
         "/command": ("seq", "torque_cmd_Nm", "torque_actual_Nm"), "/timing": ("seq",)}


@dataclasses.dataclass
class Recorded:
    segments: list[Segment]
    faults: list[str]  # "SOFT_TRACK at cycle 1234 of RUN.mcap", each trip the runs ended in


def load_recordings(paths: list[Path], rate_hz: float) -> Recorded:
    """The RUNNING stretches of each recording with both replies fresh, as Segments (a
    stretch that a trip ended without its last FAULT_LEAD_S), and the trips."""
    recorded = Recorded([], [])
    for path in paths:
        _read_into(recorded, path, rate_hz)
    return recorded


def load_segments(paths: list[Path], rate_hz: float) -> list[Segment]:
    return load_recordings(paths, rate_hz).segments


def _read_into(recorded: Recorded, path: Path, rate_hz: float) -> None:
    state: dict[int, dict[str, Any]] = {}
    command: dict[int, dict[str, Any]] = {}
    stale: set[int] = set()
    for topic, _, msg in read_recording(path, NEEDS):
        if topic == "/state":
            state[msg["seq"]] = msg
        elif topic == "/command":
            command[msg["seq"]] = msg
        elif topic == "/timing" and (msg.get("drive_tpdo_missing")
                                     or msg.get("encoder_tpdo_missing")):
            stale.add(msg["seq"])
    if not state or not command:
        raise RecordingError(f"{path}: no /state and /command messages: not an rtctl "
                             "recording, or an empty one")
    usable = sorted(k for k, m in state.items()
                    if m.get("mode") == "RUNNING" and k in command and k not in stale)
    tripped = {k: m.get("cause") for k, m in state.items() if m.get("mode") == "FAULT"
               and state.get(k - 1, {}).get("mode") != "FAULT"}
    recorded.faults += [f"{cause} at cycle {k} of {path.name}" for k, cause in
                        sorted(tripped.items())]
    lead = round(FAULT_LEAD_S * rate_hz)
    for run in np.split(np.array(usable, dtype=np.int64),
                        np.nonzero(np.diff(usable) != 1)[0] + 1) if usable else []:
        # Ended by a trip: its FAULT within a few cycles (a quick stop passes STOPPING).
        if any(k in tripped for k in range(int(run[-1]) + 1, int(run[-1]) + 1 + lead)):
            run = run[:-lead]
        if len(run) < MIN_SEGMENT_S * rate_hz:
            continue
        s = [state[k] for k in run]
        c = [command[k] for k in run]
        recorded.segments.append(Segment(
            source=str(path),
            x_c_m=np.array([m["x_c_measured_m"] for m in s], float),
            theta_rad=np.array([m["theta_measured_rad"] for m in s], float),
            torque_cmd_Nm=np.array([m["torque_cmd_Nm"] for m in c], float),
            torque_actual_Nm=np.array([m["torque_actual_Nm"] for m in c], float)))


def write_config(ident: Identification, base: RigConfig, out: Path) -> None:
    """A config with the estimates in [plant] and their intervals in [plant_intervals]; the
    other tables, [sim] aside, are the base config's (so that `rtctl gains synth --config
    out` designs for this rig), with their paths made absolute."""
    base_path = Path(base.source)
    try:
        tables = tomllib.loads(read_bounded(
            base_path, MAX_CONFIG_BYTES, "a rig config",
            lambda text: RecordingError(f"{base_path}: {text}")).decode()) if base.source else {}
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise RecordingError(f"{base_path}: cannot copy its tables: {exc}") from None
    doc: dict[str, Any] = {"plant": {}, "plant_intervals": {}}
    for name, value in dataclasses.asdict(ident.plant).items():
        doc["plant"][name] = _round(value)
    for name in INTERVAL_KEYS:
        e = ident.estimates.get(name)
        if e is not None and not e.held:
            # Rounded outward, so that the rounded estimate still lies within.
            doc["plant_intervals"][name] = [_round(e.low, -1), _round(e.high, +1)]
    for table, value in tables.items():
        if table not in NOT_COPIED:
            doc[table] = value
    # The loop inverts the identified deadzone: the band a design must cover is then what
    # the interval leaves of it, not the deadzone (beyond ~0.05 N*m problem (33) has no
    # solution within 8 N*m on the round trip's rigs).
    doc.setdefault("control", {})["deadzone_compensation_Nm"] = _round(ident.plant.deadzone_Nm)
    # Many near-alike corners: the solver's strict margin must stand above its accuracy
    # (~5e-7 here), or a certificate misses (10) at one of them by that much.
    design = doc.setdefault("design", {})
    design["lmi_margin"] = max(float(design.get("lmi_margin", 0.0)), POLYTOPE_LMI_MARGIN)
    for table, key in PATH_KEYS:
        value = doc.get(table, {}).get(key)
        if isinstance(value, str) and value and not Path(value).is_absolute():
            doc[table][key] = str((base_path.parent / value).resolve())
    when = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    header = [f"# rtctl identify, {when}: {ident.seconds:.1f} s of balancing in",
              *(f"#   {s}" for s in ident.sources),
              "# [plant]: the estimates; [plant_intervals]: what the data cannot rule out "
              "(+/-3 sigma);",
              "# [control] deadzone_compensation_Nm: the identified deadzone, which the loop "
              "inverts.",
              f"# The other tables are {base_path.name}'s ([sim] left out). Design for this "
              "rig with",
              f"#   rtctl gains synth --config {out.name} -o K.json",
              "# or copy [plant], [plant_intervals] and deadzone_compensation_Nm into the rig's "
              "config.", ""]
    try:
        out.write_text("\n".join(header) + tomli_w.dumps(doc))
    except OSError as exc:
        raise RecordingError(f"{out}: cannot write the config: {exc.strerror}") from None
    load_config(out)  # what was written reads back as a config, or this is a bug


def _round(value: Any, direction: int = 0) -> Any:
    """Six significant digits (outward when direction is -1 or +1); non-floats as they are."""
    if not isinstance(value, float) or value == 0.0:
        return value
    digits = 5 - math.floor(math.log10(abs(value)))
    scale = 10.0**digits
    if direction < 0:
        return math.floor(value * scale) / scale
    if direction > 0:
        return math.ceil(value * scale) / scale
    return round(value, digits)


Prediction = tuple[np.ndarray, np.ndarray]  # x_c (m) and θ (rad), as `predict` gives them


def plot(seg: Segment, prediction: Prediction, ident: Identification, rate_hz: float,
         out: Path) -> Path:
    """One stretch: measured x_c and θ against the model's predictions over PREDICTION_S."""
    try:
        import matplotlib
    except ImportError:
        raise UnavailableError("the plot needs matplotlib: pip install 'rtctl[plot]'") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    xc_p, th_p = prediction
    n = len(xc_p)
    t = np.arange(n) / rate_hz
    first = max(-ident.lag_cycles, 0)
    fig, ax = plt.subplots(3, 1, figsize=(11, 9), sharex=True)
    ax[0].plot(t, seg.x_c_m[first:first + n] * 1e3, lw=0.8, label="measured")
    ax[0].plot(t, xc_p * 1e3, lw=0.8, ls="--", label=f"predicted over {PREDICTION_S:g} s")
    ax[0].set_ylabel("cart position x_c (mm)")
    ax[1].plot(t, seg.theta_rad[first:first + n] * 1e3, lw=0.8, label="measured")
    ax[1].plot(t, th_p * 1e3, lw=0.8, ls="--", label=f"predicted over {PREDICTION_S:g} s")
    ax[1].set_ylabel("stick angle theta (mrad)")
    ax[2].plot(t, seg.torque_actual_Nm[first:first + n], lw=0.5, label="torque 0x6077")
    ax[2].axhline(ident.plant.deadzone_Nm, color="r", ls="--", lw=0.8, label="deadzone")
    ax[2].axhline(-ident.plant.deadzone_Nm, color="r", ls="--", lw=0.8)
    ax[2].set_ylabel("motor torque (N*m)")
    ax[2].set_xlabel("time in the stretch (s)")
    for a in ax:
        a.grid(alpha=0.3)
        a.legend(loc="upper right", fontsize=7)
    e = ident.estimates
    fig.suptitle(f"{Path(seg.source).name}: identified m_c {e['cart_mass_kg'].value:.4g} kg, "
                 f"m_s {e['stick_mass_kg'].value:.4g} kg, l_s "
                 f"{e['stick_half_length_m'].value:.4g} m, deadzone "
                 f"{e['deadzone_Nm'].value:.4g} N*m")
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def prediction_rms(segments: list[Segment], predictions: list[Prediction], lag_cycles: int
                   ) -> tuple[float, float]:
    """RMS of measured minus predicted x_c (m) and θ (rad) over all stretches."""
    err = [[], []]
    first = max(-lag_cycles, 0)
    for seg, (xc_p, th_p) in zip(segments, predictions, strict=True):
        err[0].append(seg.x_c_m[first:first + len(xc_p)] - xc_p)
        err[1].append(seg.theta_rad[first:first + len(th_p)] - th_p)
    return tuple(float(np.sqrt(np.mean(np.concatenate(e) ** 2))) for e in err)


def identify_files(paths: list[Path], cfg: RigConfig, out: Path, png: Path | None,
                   cart_mass_kg: float | None = None) -> Identification:
    """The whole of `rtctl identify RUN.mcap ...`: printed, written, plotted."""
    rate = cfg.control.rate_hz
    recorded = load_recordings(paths, rate)
    segments = recorded.segments
    try:
        ident = identify(segments, cfg.plant, rate, encoder_counts(cfg)[1], cart_mass_kg)
    except IdentificationError as exc:
        if not recorded.faults:
            raise
        raise IdentificationError(
            f"{exc}. The runs tripped: {'; '.join(recorded.faults[:5])}"
            + (f" and {len(recorded.faults) - 5} more" if len(recorded.faults) > 5 else "")
            + f" (the {FAULT_LEAD_S:g} s before each trip, the motion that tripped it, is "
            "left out)") from None
    predictions = [predict(seg, ident, rate) for seg in segments]
    ident.prediction_rms = prediction_rms(segments, predictions, ident.lag_cycles)
    print("\n".join(ident.lines()))
    write_config(ident, cfg, out)
    print(f"wrote {out}: [plant] and [plant_intervals] (design: rtctl gains synth --config "
          f"{out} -o K.json)")
    if png is not None:
        longest = max(range(len(segments)), key=lambda i: segments[i].cycles)
        try:
            written = plot(segments[longest], predictions[longest], ident, rate, png)
        except UnavailableError as exc:
            # The PNG only illustrates the fit: the config, the result, is written already.
            print(f"skipped {png}: {exc}")
        else:
            print(f"wrote {written}: measured against predicted")
    return ident


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    if args.round_trip:
        from rtctl.apps.round_trip import round_trip

        done = round_trip(args.config, args.out_dir or Path("identify-round-trip"),
                          args.seconds or 60.0)
        return ExitStatus.OK if done.ok else ExitStatus.FAILED
    if args.excite:
        return excite(args, cfg)
    if not args.recordings:
        raise RecordingError("give the recordings to identify from (RUN.mcap ...), or "
                             "--excite to record one, or --round-trip")
    out = args.output or Path("identified.toml")
    png = None if args.no_plot else (args.plot or out.with_suffix(".png"))
    try:
        identify_files(args.recordings, cfg, out, png, args.cart_mass_kg)
    except IdentificationError as exc:
        print(f"rtctl identify: {exc}; nothing written")
        return ExitStatus.FAILED
    return ExitStatus.OK


def excite(args: argparse.Namespace, cfg: RigConfig) -> int:
    """Ask the running daemon for an excitation, follow it to its end, say where it is."""
    from rtctl.runtime.control import call

    socket = args.socket or Path(cfg.paths.control_socket)
    seconds = args.seconds or 60.0
    request: dict[str, Any] = {"cmd": "excite", "seconds": seconds, "delay_s": 0.0}
    if args.amplitude_Nm is not None:
        request["amplitude_Nm"] = args.amplitude_Nm
    for key in ("bit_s", "cart_speed_mps", "cart_amplitude_m"):
        if getattr(args, key) is not None:
            request[key] = getattr(args, key)
    reply = call(socket, request, timeout=120.0)
    if not reply.get("ok"):
        print(f"rtctl identify --excite: {reply.get('error')}")
        return ExitStatus.FAILED
    print(f"{reply['message']} (the running gains allow +/-{reply['allowance_Nm']:.4f} N*m of "
          "PRBS beside it)")
    status = call(socket, {"cmd": "status"}, timeout=10.0)
    # Plant seconds, slowed on a slow host: the excitation ends by then, or something is wrong.
    give_up = time.monotonic() + (seconds + 10.0) * float(status.get("slowdown", 1.0)) + 30.0
    while not (e := status.get("excitation") or {}).get("ended"):
        if time.monotonic() > give_up:
            print(f"rtctl identify --excite: the excitation has not ended {seconds:g} s after "
                  f"it was started ({e.get('done_cycles')} of {e.get('cycles')} cycles done); "
                  "`rtctl status` shows where it stands")
            return ExitStatus.FAILED
        time.sleep(1.0)
        status = call(socket, {"cmd": "status"}, timeout=10.0)
    print(f"excitation ended: {e['ended']} ({e['done_cycles']} of {e['cycles']} cycles); "
          f"mode {status.get('mode')}")
    where = reply.get("recording", "the daemon's recording ([telemetry] record_dir)")
    print(f"recorded in {where}; once the run has stopped: rtctl identify {where}")
    return ExitStatus.OK if e["ended"].startswith("done") else ExitStatus.FAILED
