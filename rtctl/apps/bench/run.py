"""The benchmark sections and the report (see the package docstring)."""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import platform
import re
import shutil
import subprocess
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import can
import numpy as np

from rtctl.apps.bench.cpu import cpu_section
from rtctl.config import RigConfig, configs_dir, load_config
from rtctl.ring import Ring, RingReader, RingWriter, record_values
from rtctl.runtime.commands import CommandName
from rtctl.runtime.daemon import Daemon
from rtctl.sim.simulator import Simulator, on_local_bus
from rtctl_drivers.bus import CYCLE_FRAMES, bits_per_cycle

PAPER_GAINS = configs_dir() / "gains" / "paper.json"
SIM_CONFIG = configs_dir() / "sim.toml"


def pct(a: np.ndarray) -> dict[str, float]:
    if len(a) == 0:
        return {}
    p50, p99, p999 = np.percentile(a, [50, 99, 99.9])
    return {"p50": float(p50), "p99": float(p99), "p99.9": float(p999), "max": float(a.max()),
            "n": len(a)}


def bench_config(rate_hz: float, telemetry: bool) -> tuple[RigConfig, can.BusABC]:
    """The simulated rig's config on a fresh host-local channel, and the simulator's bus."""
    cfg, bus = on_local_bus(load_config(SIM_CONFIG), "rtctl-bench")
    return dataclasses.replace(
        cfg, control=dataclasses.replace(cfg.control, rate_hz=rate_hz),
        telemetry=dataclasses.replace(cfg.telemetry, enabled=telemetry, zenoh_config="",
                                      record=telemetry),
        # A bench measures timing; it must not stop itself on a timing interlock.
        supervisor=dataclasses.replace(cfg.supervisor, stale_cycles=1_000_000,
                                       overrun_streak=1_000_000,
                                       waive_timing_certificate=True)), bus


def run_loop(seconds: float, rate_hz: float = 1000.0, telemetry: bool = False,
             arm: bool = True) -> dict[str, Any]:
    """The daemon's loop against the simulator, in real time; its per-cycle records."""
    cfg, bus = bench_config(rate_hz, telemetry)
    work = Path(tempfile.mkdtemp(prefix="rtctl-bench-"))
    if telemetry:
        cfg = dataclasses.replace(cfg, telemetry=dataclasses.replace(
            cfg.telemetry, record_dir=str(work / "rec")))
    sim = Simulator(cfg, bus, tick_s=0.01)
    sim.start()
    daemon = Daemon(cfg, gains_file=PAPER_GAINS, state_dir=work / "state",
                    control_socket=work / "c.sock", telemetry_log_level="WARNING",
                    ring_capacity=1 << 20)
    try:
        daemon.start()
        loop = daemon.loop
        stop = threading.Event()
        cycles = round(seconds * rate_hz)
        th = threading.Thread(target=daemon.run, args=(stop, cycles), daemon=True)
        cpu0 = time.process_time()
        wall0 = time.monotonic()
        th.start()
        if arm:
            loop.request(CommandName.ARM, timeout=10)
        th.join()
        cpu = (time.process_time() - cpu0) / (time.monotonic() - wall0)
        recs = RingReader(daemon.ring).read()
        drops = None
        if telemetry and daemon.telemetry is not None:
            time.sleep(1.0)  # let it catch up, then count what it missed
            drops = _telemetry_drops(daemon)
        return {"records": recs, "fifo": daemon.rt.fifo, "realtime": daemon.rt.summary(),
                "cpu_share": cpu, "stats": loop.stats.summary(), "drops": drops}
    finally:
        daemon.close()
        sim.stop()


def _telemetry_drops(daemon: Daemon) -> int | None:
    rec = daemon.telemetry.recording
    daemon.telemetry.stop()
    if not rec:
        return None
    from rtctl.telemetry.recorder import read_recording
    seqs = [m["seq"] for topic, _, m in read_recording(rec) if topic == "/state"]
    return int(daemon.ring.head() - len(seqs)) if seqs else None


def cyclictest(seconds: float, period_us: int, priority: int) -> dict[str, Any]:
    exe = shutil.which("cyclictest")
    if exe is None:
        return {"error": "cyclictest not found: install rt-tests (`apt-get install rt-tests` "
                         "as root); the figures against it are not measured"}
    loops = int(seconds * 1e6 / period_us)
    r = subprocess.run([exe, "-m", "-p", str(priority), "-i", str(period_us), "-l", str(loops),
                        "-h", "20000", "-q"], capture_output=True, text=True,
                       timeout=seconds * 3 + 30)
    hist: list[tuple[int, int]] = []
    overflows = 0
    for line in r.stdout.splitlines():
        m = re.match(r"^(\d+)\s+(\d+)", line)
        if m:
            hist.append((int(m.group(1)), int(m.group(2))))
        elif line.startswith("# Histogram Overflows"):
            overflows = int(line.split(":")[1].split()[0])
    if not hist:
        return {"error": f"cyclictest printed no histogram: {r.stderr.strip()[:300]}"}
    lat = np.repeat([h[0] for h in hist], [h[1] for h in hist]).astype(float)
    fifo = "SCHED_FIFO" if r.returncode == 0 else "?"
    out = pct(lat)
    out.update({"over_1ms": int((lat > 1000).sum()) + overflows, "policy": fifo})
    return out


def jitter_section(seconds: float) -> dict[str, Any]:
    ct = cyclictest(seconds, 1000, 80)
    loop = run_loop(seconds)
    wake = loop["records"]["wake_error_us"].astype(float)
    ours = pct(wake)
    ours["over_1ms"] = int((wake > 1000).sum())
    ratios = {}
    if "p99" in ct:
        ratios = {k: ours[k] / ct[k] if ct[k] else None for k in ("p50", "p99", "p99.9", "max")}
    return {"cyclictest_us": ct, "loop_us": ours, "ratio_loop_over_cyclictest": ratios,
            "sched_fifo": loop["fifo"], "realtime": loop["realtime"], "_loop": loop}


def cost_section(loop: dict[str, Any]) -> dict[str, Any]:
    r = loop["records"]
    ring = Ring.create(1 << 12)
    w = RingWriter(ring)
    fields = record_values(mode=2, gains_version=1)
    t = []
    for _ in range(20000):
        t0 = time.perf_counter_ns()
        w.write(*fields)
        t.append(time.perf_counter_ns() - t0)
    ring.close()
    return {
        "read_sync_to_tpdo_us": pct(r["sync_to_tpdo_us"].astype(float)),
        "update_us": pct(r["compute_us"].astype(float)),
        "write_rpdo_us": pct(r["send_us"].astype(float)),
        "ring_write_us": pct(np.array(t) / 1000.0),
        "read_update_write_us": pct((r["sync_to_tpdo_us"] + r["compute_us"]
                                     + r["send_us"]).astype(float)),
        "reaction_us": pct((r["compute_us"] + r["send_us"]).astype(float)),
        "cpu_share_of_process": loop["cpu_share"],
    }


def top_rate_section(seconds_each: float, rates=(1000, 2000, 3000, 4000, 6000, 8000)
                     ) -> dict[str, Any]:
    steps = []
    best = None
    for rate in rates:
        out = run_loop(seconds_each, float(rate), arm=False)
        late = float(np.mean(out["records"]["flags"] & 4 > 0))
        steps.append({"rate_hz": rate, "late_fraction": late,
                      "missing_fraction": float(np.mean(out["records"]["flags"] & 3 > 0))})
        if late <= 0.001:
            best = rate
        else:
            break
    return {"steps": steps, "top_rate_hz": best}


def telemetry_section(seconds: float, loop_off: dict[str, Any], records: int = 50_000
                      ) -> dict[str, Any]:
    on = run_loop(seconds, telemetry=True)
    p99_on = pct(on["records"]["wake_error_us"].astype(float)).get("p99", float("nan"))
    p99_off = pct(loop_off["records"]["wake_error_us"].astype(float)).get("p99", float("nan"))
    # Throughput: a ring of 50k records, drained by the telemetry code as fast as it can.
    from rtctl.telemetry.process import Telemetry
    ring = Ring.create(1 << 16)
    w = RingWriter(ring)
    for k in range(records):
        w.write(*record_values(t_s=k * 1e-3, mode=2, gains_version=1))
    with tempfile.TemporaryDirectory() as d:
        import json as _json
        zconf = _json.dumps({"mode": "peer", "listen": {"endpoints": ["tcp/127.0.0.1:0"]},
                             "scouting": {"multicast": {"enabled": False},
                                          "gossip": {"enabled": False}}})
        tele = Telemetry(ring, "bench", zconf, Path(d), Path(d))
        t0 = time.perf_counter()
        n = 0
        while n < records - 1000:
            n += tele.step()
        rate = n / (time.perf_counter() - t0)
        tele.close()
    ring.close()
    return {"records_per_s_zenoh_and_mcap": rate, "drops_at_1kHz": on["drops"],
            "loop_wake_p99_us_on": p99_on, "loop_wake_p99_us_off": p99_off,
            "ratio_on_over_off": p99_on / p99_off if p99_off else None}


def synthesis_section(solvers: tuple[str, ...] = ("CLARABEL", "SCS")) -> dict[str, Any]:
    from rtctl.design import certify, synth
    from rtctl.design.plant import rig_polytope
    cfg = load_config()
    model = rig_polytope(cfg)
    out = {}
    for solver in solvers:
        opts = synth.SynthOptions(solver=solver)
        for name, fn in (("(33)", lambda o: synth.synthesize(model, o)),
                         ("(15)", lambda o: synth.synthesize_free_disturbance(model, o))):
            times, status, ok = [], "", False
            for _ in range(3 if solver == "CLARABEL" else 1):  # SCS takes ~10 s a solve
                try:
                    d = fn(opts)
                except synth.SynthesisError as exc:
                    status = str(exc)
                    break
                times.append(d.wall_s)
                status = d.status
                m = model.with_disturbance(d.w_upper, d.w_lower)
                ok = all(c.passed for c in certify.verify(m, d.K, d.cert, 1000.0).checks)
            out[f"{name} {solver}"] = {"wall_s_median": float(np.median(times)) if times else None,
                                       "status": status, "certificate_passes": ok}
    return out


def bus_section(stats: dict[str, Any]) -> dict[str, Any]:
    bitrate = load_config(SIM_CONFIG).bus.bitrate
    total = round(bits_per_cycle(1000.0, heartbeat_ms=0))  # the cycle's own frames
    return {"frames_per_cycle": len(CYCLE_FRAMES), "bits_per_cycle": total,
            "bitrate": bitrate, "bus_time_us": 1e6 * total / bitrate,
            "bus_load_at_1kHz": 1000.0 * total / bitrate,
            "bus_limit_hz": bitrate / total,  # the highest rate the bus itself can carry
            "measured_sync_to_last_tpdo_p50_us": stats.get("p50")}


def top_rate_text(rep: dict[str, Any]) -> str:
    """The top rate as one phrase everywhere: a rate, or that even the lowest tried failed."""
    top, steps = rep["top_rate"]["top_rate_hz"], rep["top_rate"]["steps"]
    if top is None:
        return f"below {steps[0]['rate_hz']} Hz (the lowest rate tried was late too often)"
    return f"{top} Hz"


def goals(rep: dict[str, Any]) -> list[tuple[str, str, str]]:
    j, c, t = rep["jitter"], rep["cost"], rep["telemetry"]
    rows = []

    def row(name: str, value: float | None, limit: float, text: str) -> None:
        if value is None:
            rows.append((name, "not measured", "-"))
        else:
            rows.append((name, "met" if value <= limit else "NOT met", text.format(v=value)))

    r = j["ratio_loop_over_cyclictest"]
    row("wake p99 <= 1.0 x cyclictest p99", r.get("p99"), 1.0, "ratio {v:.2f}")
    row("wake p99.9 <= 2 x cyclictest p99.9", r.get("p99.9"), 2.0, "ratio {v:.2f}")
    ct_over = j["cyclictest_us"].get("over_1ms")
    row("late cycles <= cyclictest wake-ups over 1 ms",
        None if ct_over is None else j["loop_us"]["over_1ms"] - ct_over, 0, "excess {v:.0f}")
    row("read+update+write p99 <= 100 us", c["read_update_write_us"].get("p99"), 100,
        "{v:.0f} us")
    row("reaction p99 <= 150 us", c["reaction_us"].get("p99"), 150, "{v:.0f} us")
    # The loop is not the bottleneck if it keeps time at every rate tried up to the bus's.
    top, tried = rep["top_rate"]["top_rate_hz"], rep["top_rate"]["steps"]
    limit = rep["bus"]["bus_limit_hz"]
    wanted = max((st["rate_hz"] for st in tried if st["rate_hz"] <= limit), default=0)
    rows.append((f"the loop is never the bottleneck below the bus limit ({limit:.0f} Hz)",
                 "met" if top is not None and top >= wanted else "NOT met",
                 f"top rate {top_rate_text(rep)}"))
    row("zero telemetry drops at 1 kHz", t["drops_at_1kHz"], 0, "{v} dropped")
    row("wake p99 with telemetry <= 1.1 x without", t["ratio_on_over_off"], 1.1, "ratio {v:.2f}")
    s = rep["synthesis"].get("(33) CLARABEL", {})
    row("problem (33) under 0.3 s", s.get("wall_s_median"), 0.3, "{v:.3f} s")
    lock = rep["cpu"]["lockstep"]
    cost = lock["cpu_us_per_cycle"]
    row("daemon loop CPU <= 80 us per cycle (lockstep, telemetry on)", cost["loop_thread"], 80,
        "{v:.0f} us")
    row("simulator CPU <= 80 us per SYNC (lockstep)", cost["simulator"], 80, "{v:.0f} us")
    row("lockstep >= 10x real time", 1 / lock["real_time_factor"], 0.1,
        f"{lock['real_time_factor']:.1f}x")
    for mode in ("realtime", "realtime_sim_process"):
        r = rep["cpu"][mode]
        rows.append((f"{mode}: balanced at 1x, no late cycle",
                     "met" if r["balanced"] and r["late"] == 0 else "NOT met",
                     f"{r['final_mode']}, {r['late']} late of {r['cycles']}"))
    return rows


def markdown(rep: dict[str, Any]) -> str:
    j, c = rep["jitter"], rep["cost"]
    m = rep["machine"]
    lines = [f"rtctl bench ({'quick' if rep['quick'] else 'full'}, {rep['seconds']:g} s per run) "
             f"on {m['host']}: {m['cpus']} CPUs, {m['kernel']}, Python {m['python']}, "
             f"{rep['date']}", "",
             "| figure | p50 | p99 | p99.9 | max |", "|---|---|---|---|---|"]

    def add(name: str, p: dict[str, Any]) -> None:
        if "error" in p:
            lines.append(f"| {name} | not measured: {p['error']} | | | |")
        elif p:
            lines.append(f"| {name} | {p['p50']:.1f} | {p['p99']:.1f} | {p['p99.9']:.1f} | "
                         f"{p['max']:.1f} |")

    add("cyclictest wake error (us)", j["cyclictest_us"])
    add("loop wake error (us)", j["loop_us"])
    add("SYNC -> last TPDO (us)", c["read_sync_to_tpdo_us"])
    add("update (us)", c["update_us"])
    add("RPDO write (us)", c["write_rpdo_us"])
    add("ring write (us)", c["ring_write_us"])
    add("reaction: last TPDO -> RPDO (us)", c["reaction_us"])
    lines += ["", f"SCHED_FIFO: {j['sched_fifo']}; {j['realtime']}",
              f"CPU share of the loop process (with the simulator in it): "
              f"{c['cpu_share_of_process']:.2f}",
              f"top rate (<= 0.1 % late): {top_rate_text(rep)}; bus limit "
              f"{rep['bus']['bus_limit_hz']:.0f} Hz ({rep['bus']['bits_per_cycle']} bits/cycle "
              f"at {rep['bus']['bitrate']} bit/s = {100 * rep['bus']['bus_load_at_1kHz']:.0f} % "
              f"at 1 kHz); telemetry "
              f"{rep['telemetry']['records_per_s_zenoh_and_mcap']:.0f} records/s", "",
              "| synthesis | median wall (s) | status | certificate |", "|---|---|---|---|"]
    for name, s in rep["synthesis"].items():
        w = s["wall_s_median"]
        lines.append(f"| {name} | {'-' if w is None else f'{w:.3f}'} | {s['status'][:40]} | "
                     f"{'passes' if s['certificate_passes'] else 'FAILS'} |")
    lines += ["", "| CPU per cycle (us) | loop thread | daemon's other threads | telemetry "
              "process | simulator | total | plant s / wall s |", "|---|---|---|---|---|---|---|"]
    for mode, r in rep["cpu"].items():
        c = r["cpu_us_per_cycle"]
        lines.append(f"| {mode} | {c['loop_thread']:.0f} | {c['daemon_other_threads']:.1f} | "
                     f"{c['telemetry_process']:.0f} | {c['simulator']:.0f} | {c['total']:.0f} | "
                     f"{r['real_time_factor']:.2f} |")
    lines += ["", "| goal | verdict | measured |", "|---|---|---|"]
    lines += [f"| {g} | {v} | {t} |" for g, v, t in rep["goals"]]
    return "\n".join(lines)


def run_bench(quick: bool, output: Path, seconds: float | None = None) -> int:
    # Each timed run ends with the loop stopping; the simulated drive then rightly reports
    # SYNC and heartbeat lost. That is not news here.
    logging.getLogger("rtctl.sim").setLevel(logging.ERROR)
    logging.getLogger("rtctl").setLevel(logging.ERROR)
    seconds = seconds or (10.0 if quick else 60.0)
    rep: dict[str, Any] = {
        "quick": quick, "seconds": seconds, "date": time.strftime("%Y-%m-%d %H:%M UTC",
                                                                  time.gmtime()),
        "machine": {"host": platform.node(), "kernel": platform.release(),
                    "cpus": len(os.sched_getaffinity(0)),
                    "python": platform.python_version()},
    }
    print(f"rtctl bench: {'quick' if quick else 'full'} run, {seconds:g} s per timed run",
          flush=True)
    rep["cpu"] = cpu_section(seconds)
    print("  CPU per cycle done", flush=True)
    rep["jitter"] = jitter_section(seconds)
    if "error" in rep["jitter"]["cyclictest_us"]:
        print(f"  {rep['jitter']['cyclictest_us']['error']}", flush=True)
    loop_off = rep["jitter"].pop("_loop")
    rep["cost"] = cost_section(loop_off)
    print("  jitter and cycle cost done", flush=True)
    rep["top_rate"] = top_rate_section(min(seconds, 2.0) if quick else 10.0)
    print("  top rate done", flush=True)
    # Issue 5 asks for the drop count at 1 kHz over 10 minutes: the full run does that.
    rep["telemetry"] = telemetry_section(seconds if quick else 600.0, loop_off,
                                         records=10_000 if quick else 50_000)
    print("  telemetry done", flush=True)
    rep["synthesis"] = synthesis_section(("CLARABEL",) if quick else ("CLARABEL", "SCS"))
    rep["bus"] = bus_section(rep["cost"]["read_sync_to_tpdo_us"])
    rep["goals"] = goals(rep)
    output.write_text(json.dumps(rep, indent=2, default=float))
    md = markdown(rep)
    output.with_suffix(".md").write_text(md + "\n")
    print(md)
    print(f"\nwrote {output} and {output.with_suffix('.md')}")
    return 0
