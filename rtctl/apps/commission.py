# Over 450 lines: the commissioning sequence, each step with its question and measurement.
"""`rtctl commission`: the first day on a real rig, one step at a time (DESIGN.md §11).

With the daemon stopped it opens the two devices itself, the drive's torque limit 0x6072 at
[commissioning] torque_limit_Nm: the drive holds every torque to it whatever becomes of this
process, and its RPDO deadline and heartbeat watch stop the motor if the process dies.
The steps, in this order (each also alone: `rtctl commission home|breakaway|stick`):

1. home: the sign of torque against 0x6064 (a slow ramp until the cart moves), both end
   stops at homing_speed_mps, the centre between them, the usable travel (a config whose
   track exceeds it is refused), and back to the centre;
2. breakaway: from rest, a slow torque ramp each way until the cart moves: the paper's
   deadzone δ as this rig has it, Coulomb friction included;
3. stick: held upright and still for stick_hold_s (the zero, and the noise), then tilted
   toward +x (the sign). After homing, so that +x means something to the operator: the end
   that positive torque drives the cart to, the last one homing touched.

Each step's values go into a new version of the record as soon as the step is done, with
the current one's other steps if it is this rig's; a step that fails or is interrupted
(SIGINT, SIGTERM) adds nothing, and what was kept is said.
"""

from __future__ import annotations

import dataclasses
import math
import signal
import sys
import time
from collections import deque
from collections.abc import Callable
from enum import Enum
from typing import Protocol

from rtctl.config import CommissioningParams, RigConfig
from rtctl.design.plant import force_per_torque
from rtctl.driver_setup import cycle_timing
from rtctl.errors import ExitStatus, RtctlError
from rtctl.runtime.commissioning import (
    Breakaway,
    Cart,
    Record,
    Stick,
    counts_per_rev,
    metres_per_count,
)
from rtctl.runtime.devices import Devices
from rtctl_drivers import cia402
from rtctl_drivers.cia402 import PowerState, controlword_toward, power_state
from rtctl_drivers.rig import Reading
from rtctl_drivers.units import Units

STEPS = ("home", "breakaway", "stick")
# The speed loop's bandwidth, rad/s: its PI gains are the config's cart and stick masses.
SPEED_LOOP_RADPS = 40.0
SPEED_WINDOW_CYCLES = 5  # the cart's speed: a difference over this many cycles
STALL_S = 0.25  # pressing with nearly all the torque, moving less than STALL_MOVE_M
STALL_MOVE_M = 1e-4
STILL_MPS = 2e-3  # slower than this the cart counts as at rest
MISSING_LIMIT = 100  # cycles in a row without both TPDOs: the bus is not what it should be


class CommissionError(RtctlError):
    """A step that found the rig not as it must be; the message says what to do."""

    exit_status = ExitStatus.FAILED


class Ask(Enum):
    """What a step needs of the person at the rig, and what it tells them."""

    CLEAR_TRACK = ("The cart will move on its own, with at most {torque:g} N*m: to both end "
                   "stops at {speed:g} m/s and back to the centre, then a little each way. Keep "
                   "hands off the track; take the stick off or let it hang.")
    HOLD_UPRIGHT = "Hold the stick upright and still, for {hold:g} s once you confirm."
    TILT_POSITIVE = ("Tilt the top of the stick toward the +x end (the one positive torque "
                     "drives the cart to: homing touched it last) by {tilt:g} rad or more, "
                     "and hold it there.")

    def text(self, p: CommissioningParams) -> str:
        return self.value.format(torque=p.torque_limit_Nm, speed=p.homing_speed_mps,
                                 hold=p.stick_hold_s, tilt=p.stick_tilt_rad)


class Operator(Protocol):
    def ask(self, what: Ask, text: str) -> None:
        """Return once the operator has done `what` (raise CommissionError if they cannot)."""


# The TPDOs decoded as counts: the loop's units with one "metre" and one "radian" per count.
def counts_units(cfg: RigConfig) -> Units:
    return Units(cart_m_per_count=1.0, cart_sign=1, cart_zero_counts=0,
                 stick_rad_per_count=1.0, stick_sign=1, stick_zero_counts=0,
                 rated_torque_Nm=cfg.sensors.rated_torque_mNm / 1000.0)


class Bench:
    """The rig as commissioning moves it: one cycle at a time, SYNC → read → write, at the
    config's rate (in lockstep, as fast as the simulator answers)."""

    def __init__(self, devices: Devices, cfg: RigConfig, lockstep: bool) -> None:
        self.rig = devices.rig(counts_units(cfg))
        self.cfg = cfg
        self.timing = cycle_timing(cfg, lockstep)  # the control loop's
        self.period_s = self.timing.period_s
        self.limit_Nm = cfg.commissioning.torque_limit_Nm
        self.k = 0
        self._t0 = time.monotonic()
        self._missing = 0
        self.cart: deque[int] = deque(maxlen=SPEED_WINDOW_CYCLES + 1)

    @property
    def t_s(self) -> float:
        return self.k * self.period_s

    def cycle(self, torque_Nm: float = 0.0, target: int = cia402.DISABLED) -> Reading:
        """One period: SYNC, both TPDOs, the RPDO with the torque (clamped) toward `target`."""
        if not self.timing.lockstep:
            delay = self._t0 + self.k * self.timing.wall_period_s - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        t_sync = time.monotonic()
        self.rig.sync(self.k * self.period_s, self.k * self.period_s)  # plant time, its slot
        r = self.rig.read(t_sync, self.timing.read_budget_s, self.timing.lockstep)
        self._missing = 0 if r.got_drive and r.got_encoder else self._missing + 1
        if self._missing > MISSING_LIMIT:
            self.rig.write(cia402.CW_DISABLE_VOLTAGE, 0.0, heartbeat=False)
            raise CommissionError(f"no TPDO from the {'drive' if not r.got_drive else 'encoder'}"
                                  f" for {MISSING_LIMIT} cycles: is it on the bus, and started?")
        if power_state(r.statusword) in (PowerState.FAULT, PowerState.FAULT_REACTION):
            self.rig.write(cia402.CW_DISABLE_VOLTAGE, 0.0, heartbeat=False)
            raise CommissionError(f"the drive is in FAULT (statusword 0x{r.statusword:04X}): "
                                  "read its error code 0x603F, clear the cause, then again")
        torque = max(-self.limit_Nm, min(self.limit_Nm, torque_Nm))
        self.rig.write(controlword_toward(r.statusword, target), torque,
                       heartbeat=self.timing.heartbeat_due(self.k))
        self.cart.append(round(r.cart_m))
        self.k += 1
        return r

    def counts_per_s(self) -> float:
        """0x6064's rate over the last few cycles."""
        c = self.cart
        return (c[-1] - c[0]) / ((len(c) - 1) * self.period_s) if len(c) > 1 else 0.0

    def until(self, done: Callable[[Reading], bool], seconds: float, what: str,
              torque: Callable[[], float] = lambda: 0.0, target: int = cia402.DISABLED
              ) -> Reading:
        """Cycle until `done`; CommissionError naming `what` after `seconds` of plant time."""
        end = self.k + round(seconds / self.period_s)
        while self.k < end:
            r = self.cycle(torque(), target)
            if done(r):
                return r
        raise CommissionError(f"{what}: not within {seconds:g} s")

    def enable(self) -> None:
        self.until(lambda r: power_state(r.statusword) == PowerState.ENABLED, 1.0,
                   "the drive did not reach OPERATION ENABLED", target=cia402.ENABLED)

    def disable(self) -> None:
        self.until(lambda r: power_state(r.statusword) != PowerState.ENABLED, 1.0,
                   "the drive did not leave OPERATION ENABLED")


class CartMotion:
    """The cart moved by torque with the drive enabled: a speed loop for homing, ramps for
    the breakaway. `sign` is +1 when positive torque makes 0x6064 count up."""

    def __init__(self, bench: Bench, m_per_count: float, sign: int = 1) -> None:
        self.bench = bench
        self.p = bench.cfg.commissioning
        self.m_per_count = m_per_count
        self.sign = sign
        plant = bench.cfg.plant
        mass_kg = plant.cart_mass_kg + plant.stick_mass_kg
        self.kp = mass_kg * SPEED_LOOP_RADPS / force_per_torque(plant)  # N*m per m/s
        self.ki = self.kp * SPEED_LOOP_RADPS / 4  # N*m per m: critically damped

    def x_m(self) -> float:
        return self.sign * self.bench.cart[-1] * self.m_per_count

    def v_mps(self) -> float:
        return self.sign * self.bench.counts_per_s() * self.m_per_count

    def ramp_until_moving(self, direction: int, what: str) -> tuple[float, int]:
        """Torque up from 0 at breakaway_ramp_Nm_per_s toward `direction` until 0x6064 has
        moved breakaway_move_m: the torque then, and which way the counts went."""
        b, p = self.bench, self.p
        moved = max(1, math.ceil(p.breakaway_move_m / self.m_per_count))
        start_k, start = b.k, b.cart[-1]

        def torque() -> float:
            return direction * p.breakaway_ramp_Nm_per_s * (b.k - start_k) * b.period_s

        seconds = p.torque_limit_Nm / p.breakaway_ramp_Nm_per_s
        try:
            b.until(lambda r: abs(round(r.cart_m) - start) >= moved, seconds, what,
                    torque, cia402.ENABLED)
        except CommissionError:
            raise CommissionError(
                f"{what}: the cart did not move under {direction * p.torque_limit_Nm:+g} N*m "
                "([commissioning] torque_limit_Nm): is it against an end stop, braked, or the "
                "motor not connected? Move it off the stop by hand") from None
        return abs(torque()), 1 if b.cart[-1] > start else -1

    def come_to_rest(self) -> None:
        still, count = round(0.1 / self.bench.period_s), 0

        def rested(_r: Reading) -> bool:
            nonlocal count
            count = count + 1 if abs(self.v_mps()) < STILL_MPS else 0
            return count >= still

        self.bench.until(rested, 5.0, "the cart did not come to rest at zero torque",
                         target=cia402.ENABLED)

    def drive_at(self, speed: Callable[[], float], done: Callable[[float], bool],
                 seconds: float, what: str) -> None:
        """The speed loop (PI, anti-windup by clamping) at speed() m/s until done(torque)."""
        b = self.bench
        integral = torque = 0.0

        def command() -> float:
            nonlocal integral, torque
            error = speed() - self.v_mps()
            integral = max(-b.limit_Nm, min(b.limit_Nm, integral + self.ki * error * b.period_s))
            torque = max(-b.limit_Nm, min(b.limit_Nm, self.kp * error + integral))
            return torque

        b.until(lambda _r: done(torque), seconds, what, command, cia402.ENABLED)

    def seek_end_stop(self, direction: int) -> int:
        """Toward `direction` at homing_speed_mps until the cart stalls against the stop
        with nearly all of the torque limit; 0x6064 there."""
        b, p = self.bench, self.p
        window = round(STALL_S / b.period_s)
        history: deque[float] = deque(maxlen=window)

        def stalled(torque: float) -> bool:
            history.append(self.x_m())
            return (len(history) == window and abs(torque) >= 0.9 * b.limit_Nm
                    and abs(history[-1] - history[0]) < STALL_MOVE_M)

        track = 2 * b.cfg.plant.track_half_length_m
        self.drive_at(lambda: direction * p.homing_speed_mps, stalled,
                      (track + 0.1) / p.homing_speed_mps + 5.0,
                      f"no end stop toward {'+' if direction > 0 else '-'}x within "
                      f"{track + 0.1:g} m")
        return b.cart[-1]

    def move_to(self, counts: int) -> None:
        """To 0x6064 = counts (the centre) at up to homing_speed_mps; there at rest."""
        p = self.p
        target_m = self.sign * counts * self.m_per_count
        settled = 0

        def speed() -> float:
            return max(-p.homing_speed_mps, min(p.homing_speed_mps,
                                                5.0 * (target_m - self.x_m())))

        def there(_torque: float) -> bool:
            nonlocal settled
            near = abs(target_m - self.x_m()) < 5e-4 and abs(self.v_mps()) < STILL_MPS
            settled = settled + 1 if near else 0
            return settled >= 100

        self.drive_at(speed, there, 2 * self.bench.cfg.plant.track_half_length_m
                      / p.homing_speed_mps + 5.0, "the cart did not settle at the centre")


def home(bench: Bench, operator: Operator, m_per_count: float) -> Cart:
    cfg, p = bench.cfg, bench.cfg.commissioning
    operator.ask(Ask.CLEAR_TRACK, Ask.CLEAR_TRACK.text(p))
    bench.enable()
    probe = CartMotion(bench, m_per_count)
    _, sign = probe.ramp_until_moving(+1, "the sign of torque")
    motion = CartMotion(bench, m_per_count, sign)
    motion.come_to_rest()
    minus = motion.seek_end_stop(-1)
    plus = motion.seek_end_stop(+1)
    centre = round((minus + plus) / 2)
    travel_m = abs(plus - minus) * m_per_count
    motion.move_to(centre)
    bench.disable()
    track_m = 2 * cfg.plant.track_half_length_m
    if track_m > travel_m + 1e-3:
        raise CommissionError(
            f"the usable travel between the end stops is {travel_m:.4f} m, less than the "
            f"config's track 2 x [plant] track_half_length_m = {track_m:g} m: set "
            f"track_half_length_m <= {travel_m / 2:.4f} m (and the supervisor's limits below "
            "it), or find what blocks the cart")
    return Cart(sign, centre, m_per_count, travel_m, (minus, plus))


def breakaway(bench: Bench, m_per_count: float, sign: int) -> Breakaway:
    motion = CartMotion(bench, m_per_count, sign)
    bench.enable()
    found = []
    for direction in (+1, -1):
        motion.come_to_rest()
        torque, _ = motion.ramp_until_moving(direction, "breakaway")
        found.append(torque)
    motion.come_to_rest()
    bench.disable()
    return Breakaway(*found)


def stick(bench: Bench, operator: Operator) -> Stick:
    cfg, p = bench.cfg, bench.cfg.commissioning
    cpr = cfg.sensors.stick_counts_per_rev
    operator.ask(Ask.HOLD_UPRIGHT, Ask.HOLD_UPRIGHT.text(p))
    held = sorted(_stick_counts(bench, p.stick_hold_s))
    zero, span = held[len(held) // 2], held[-1] - held[0]
    mean = sum(held) / len(held)
    rms = math.sqrt(sum((c - mean) ** 2 for c in held) / len(held))
    if span > p.stick_steady_counts:
        raise CommissionError(
            f"the stick's reading spanned {span} counts ({rms:.1f} counts rms) in "
            f"{p.stick_hold_s:g} s held upright, more than [commissioning] stick_steady_counts "
            f"= {p.stick_steady_counts}: hold it still (or look at the encoder's wiring and "
            "coupling), then `rtctl commission stick`")
    operator.ask(Ask.TILT_POSITIVE, Ask.TILT_POSITIVE.text(p))
    tilted = sorted(_stick_counts(bench, 0.5))
    delta = tilted[len(tilted) // 2] - zero
    least = p.stick_tilt_rad / (2 * math.pi) * cpr
    if abs(delta) < least:
        raise CommissionError(
            f"tilted, the stick read {delta:+d} counts ({delta * 2 * math.pi / cpr:+.4f} rad) "
            f"from upright: tilt it at least [commissioning] stick_tilt_rad = "
            f"{p.stick_tilt_rad:g} rad, then `rtctl commission stick`")
    return Stick(1 if delta > 0 else -1, zero, cpr, round(rms, 3), span)


def _stick_counts(bench: Bench, seconds: float) -> list[int]:
    """0x6004 (signed, counts) each cycle for `seconds`, the drive disabled."""
    return [round(bench.cycle().stick_rad) for _ in range(round(seconds / bench.period_s))]


@dataclasses.dataclass
class Outcome:
    record: Record
    done: list[str]
    failure: CommissionError | None = None
    interrupted: str | None = None  # the step a signal ended


def commission(cfg: RigConfig, devices: Devices, operator: Operator, base: Record | None,
               steps: tuple[str, ...], lockstep: bool,
               say: Callable[[str], None] = print,
               keep: Callable[[Record, str], None] = lambda record, step: None) -> Outcome:
    """Run `steps` in order on the rig; the record is `base`'s (if it is this rig's and
    agrees with the config, else a new one) with what the steps measured, handed to `keep`
    after each step. A step that fails or is interrupted ends the run; the steps before it
    count."""
    seen = devices.seen
    record = Record.new(cfg, seen)
    if base is not None and (base.drive, base.encoder, base.scaling) == (
            seen.drive, seen.encoder, seen.scaling) and not base.config_problems(cfg):
        record = dataclasses.replace(base, date=record.date, rig=record.rig)
    devices.start()
    bench = Bench(devices, cfg, lockstep)
    m_per_count = metres_per_count(seen.scaling, cfg)
    done: list[str] = []
    step = steps[0]
    try:
        for step in steps:
            say(f"-- {step}")
            if step == "home":
                cart = home(bench, operator, m_per_count)
                record = dataclasses.replace(record, cart=cart)
                say(f"cart: positive torque counts 0x6064 {'up' if cart.sign > 0 else 'down'} "
                    f"(sign {cart.sign:+d}); end stops at {cart.end_stops_counts[0]} and "
                    f"{cart.end_stops_counts[1]} counts; centre {cart.zero_counts} counts; "
                    f"travel {cart.travel_m:.4f} m; {m_per_count * 1e6:.4g} um per count")
            elif step == "breakaway":
                if record.cart is None:
                    raise CommissionError("breakaway needs the cart's sign: run `rtctl "
                                          "commission home` first")
                b = breakaway(bench, m_per_count, record.cart.sign)
                record = dataclasses.replace(record, breakaway=b)
                say(f"breakaway: +{b.positive_Nm:.4f} N*m, -{b.negative_Nm:.4f} N*m "
                    f"(deadzone plus Coulomb friction)")
            else:
                s = stick(bench, operator)
                record = dataclasses.replace(record, stick=s)
                say(f"stick: upright at {s.zero_counts} counts, steady within {s.span_counts} "
                    f"counts ({s.noise_rms_counts:.2f} rms); tilting toward +x counts "
                    f"{'up' if s.sign > 0 else 'down'} (sign {s.sign:+d})")
            done.append(step)
            keep(record, step)
    except CommissionError as exc:
        return Outcome(record, done, exc)
    except KeyboardInterrupt:  # SIGINT, or SIGTERM as `run` maps it
        return Outcome(record, done, interrupted=step)
    finally:
        _leave_safe(bench)
    return Outcome(record, done)


def _leave_safe(bench: Bench) -> None:
    """The drive disabled, whatever happened: a few cycles of shutdown at zero torque."""
    try:
        for _ in range(20):
            bench.cycle()
    except RtctlError:
        bench.rig.write(cia402.CW_DISABLE_VOLTAGE, 0.0, heartbeat=False)


def advice(cfg: RigConfig, record: Record) -> list[str]:
    """Where the config and the record differ (the daemon takes the record's), and what
    the design needs."""
    sn, lines = cfg.sensors, []
    for part, name in ((record.cart, "cart"), (record.stick, "stick")):
        if part is None:
            continue
        for key, value in ((f"{name}_sign", part.sign), (f"{name}_zero_counts", part.zero_counts)):
            if getattr(sn, key) != value:
                lines.append(f"[sensors] {key} = {getattr(sn, key):+d}, but the record's is "
                             f"{value:+d}")
    per_rev, _ = counts_per_rev(record.scaling, cfg)
    if per_rev != sn.cart_counts_per_rev:
        lines.append(f"[sensors] cart_counts_per_rev = {sn.cart_counts_per_rev}, but the "
                     f"drive's feed constant makes 0x6064 count {per_rev:g} per revolution")
    if (b := record.breakaway) is not None and b.deadzone_Nm > cfg.plant.deadzone_Nm:
        lines.append(f"the breakaway torque {b.deadzone_Nm:.4f} N*m exceeds [plant] "
                     f"deadzone_Nm = {cfg.plant.deadzone_Nm:g} N*m, the band the gains are "
                     f"certified for: set `deadzone_Nm = {b.deadzone_Nm:.4f}` in [plant] and "
                     "run `rtctl gains synth` for this rig")
    return lines


# -- the command ---------------------------------------------------------------------------
class TerminalOperator:
    """The person at the rig, at this terminal: each request printed, Enter to go on."""

    def __init__(self, confirmed: bool) -> None:
        self.confirmed = confirmed  # --yes: no need to confirm what needs no hands

    def ask(self, what: Ask, text: str) -> None:
        print(text, flush=True)
        if self.confirmed and what == Ask.CLEAR_TRACK:
            return
        try:
            input("Press Enter when done (Ctrl-C stops, the drive disabled): ")
        except EOFError:
            raise CommissionError("this step needs a person at the rig, and stdin is closed: "
                                  "run it at a terminal" + (" (--yes only confirms the track "
                                  "is clear)" if what != Ask.CLEAR_TRACK else ", or with --yes")
                                  ) from None


class SimulatedHand:
    """The embedded simulator's operator: it does with the stick what it is asked."""

    TILT_RAD = 0.1

    def __init__(self, sim) -> None:
        self.sim = sim

    def ask(self, what: Ask, text: str) -> None:
        print(f"(asked, and done by the simulated hand) {text}", flush=True)
        if what == Ask.HOLD_UPRIGHT:
            self.sim.hold_stick(0.0)
        elif what == Ask.TILT_POSITIVE:
            self.sim.hold_stick(self.TILT_RAD)


def daemon_running(path) -> bool:
    from rtctl.runtime import control

    try:
        control.connect(path, 1.0).close()
    except control.ControlError:
        return False
    return True


def run(args) -> int:
    """`rtctl commission [STEP]`, from its parsed arguments."""
    from pathlib import Path

    from rtctl.config import load_config
    from rtctl.runtime.commissioning import CommissioningStore

    cfg = load_config(args.config)
    state_dir = Path(args.state_dir or cfg.paths.state_dir)
    store = CommissioningStore(state_dir / "commissioning")
    if args.step == "show":
        current = store.current()
        if current is None:
            print(f"no commissioning record in {store.root}: run `rtctl commission`")
            return ExitStatus.FAILED
        version, record = current
        print(f"commissioning record version {version} ({store.path_of(version)}): "
              f"{record.summary()}")
        if record.missing():
            print("incomplete: no " + ", ".join(record.missing()) + " step yet")
        for line in advice(cfg, record):
            print(f"note: {line}")
        if problems := record.config_problems(cfg):
            print("not for this config, the daemon will not use it: " + "; ".join(problems))
            return ExitStatus.FAILED
        return ExitStatus.OK
    socket = Path(args.socket or cfg.paths.control_socket)
    if not args.embedded_sim and daemon_running(socket):
        raise CommissionError(f"the daemon answers at {socket}: stop it first (`systemctl stop "
                              "rtctl`); commissioning moves the rig itself")
    steps = STEPS if args.step == "all" else (args.step,)
    try:
        base = store.current()
    except RtctlError as exc:
        print(f"rtctl: the current record is not used: {exc}")
        base = None
    sim = None
    if args.embedded_sim:
        from rtctl.sim.simulator import Simulator, on_local_bus

        cfg, bus = on_local_bus(cfg, "rtctl-commission")
        sim = Simulator(cfg, bus, lockstep=True).start()
    operator: Operator = SimulatedHand(sim) if sim is not None else TerminalOperator(args.yes)
    kept: list[str] = []

    def keep(record: Record, step: str) -> None:
        version = store.add(record)
        kept.append(f"{step} as version {version}")
        print(f"wrote commissioning record version {version} ({step}): "
              f"{store.path_of(version)}", flush=True)

    signalled: list[int] = []

    def interrupt(signum: int, frame: object) -> None:
        signalled.append(signum)
        raise KeyboardInterrupt

    # SIGTERM too ends the step under way with the drive disabled and says what was kept.
    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        devices = Devices(cfg, torque_limit_Nm=cfg.commissioning.torque_limit_Nm)
        try:
            outcome = commission(cfg, devices, operator, base[1] if base else None, steps,
                                 lockstep=sim is not None, keep=keep)
        finally:
            devices.close()
    finally:
        signal.signal(signal.SIGTERM, previous)
        if sim is not None:
            sim.stop()
    if outcome.done:
        print(outcome.record.summary())
        if outcome.record.missing():
            print("still to do: " + ", ".join(f"`rtctl commission {m if m != 'cart' else 'home'}`"
                                             for m in outcome.record.missing()))
        for line in advice(cfg, outcome.record):
            print(f"note: {line}")
    if outcome.interrupted is not None:
        signum = signalled[-1] if signalled else signal.SIGINT
        print(f"rtctl: commissioning interrupted by {signal.Signals(signum).name} during "
              f"{outcome.interrupted}, the drive disabled; kept: "
              f"{', '.join(kept) if kept else 'nothing'}; {outcome.interrupted} not recorded",
              file=sys.stderr)
        return 128 + signum
    if outcome.failure is not None:
        raise outcome.failure
    return ExitStatus.OK
