"""The telemetry process: reads the loop's ring, publishes on Zenoh, records MCAP.

It is a process of its own so that encoding, Zenoh and MCAP chunk flushes (2.5–9 ms
stalls) never take the loop's GIL. The daemon starts it and restarts it if it dies; the
loop never waits for it: a slow or dead telemetry process only loses ring records, and
the loss is counted and reported as an event. When the daemon dies (SIGKILL, a crash),
this process reads what the ring still holds, closes the MCAP file (so it is complete,
footer and summary included) and exits: the run's last seconds are the ones wanted then.

Zenoh (outward only: nothing here subscribes, so nothing received changes the rig): a
client of the router, with the key space of `rtctl.telemetry.keyspace`. While the router
is down the process records on and tries again every second.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from rtctl import __version__
from rtctl.config import (
    MAX_ZENOH_CONFIG_BYTES,
    ConfigError,
    RigConfig,
    TelemetryParams,
    load_config,
)
from rtctl.files import read_bounded
from rtctl.journal import setup_logging
from rtctl.ring import (
    FLAG_DISCARDED,
    FLAG_DRIVE_CROSSED,
    FLAG_DRIVE_MISSING,
    FLAG_ENCODER_CROSSED,
    FLAG_ENCODER_MISSING,
    FLAG_LATE,
    Ring,
    RingReader,
)
from rtctl.telemetry import foxglove, keyspace, schema
from rtctl.telemetry.recorder import Recorder

log = logging.getLogger("rtctl.telemetry")
POLL_S = 0.01  # of plant time: x --slowdown on a slowed rig
# How often a stopped recording tries a new file, and an open one checks it still exists.
RECORDING_RETRY_S = 1.0


class Telemetry:
    def __init__(self, ring: Ring, rig: str, zenoh_config: str | None, record_dir: Path | None,
                 gains_dir: Path, state_batch: int = TelemetryParams.state_batch,
                 status_hz: float = TelemetryParams.status_hz,
                 rotate_bytes: int = int(TelemetryParams.rotate_mb * 2**20),
                 chunk_bytes: int = int(TelemetryParams.chunk_kb * 2**10),
                 skip_backlog: bool = False, config: RigConfig | None = None) -> None:
        self.reader = RingReader(ring)
        # A restarted process starts at the head: the one before it recorded the rest.
        self.reader.next_seq = ring.head() + 1 if skip_backlog else max(
            1, ring.head() - ring.capacity + 2)
        self.rig = rig
        self.gains_dir = gains_dir
        self.state_batch = state_batch
        self.status_period = 1.0 / status_hz
        cfg = config or load_config()
        self.view = foxglove.RigView.of(cfg)
        # What every file of the run says it was made by, with which config and gains.
        config_text = Path(cfg.source).read_text() if cfg.source else ""
        self._standing = {"rtctl": {"version": __version__, "rig": rig},
                          "rtctl.config": {"path": str(cfg.source or "(defaults)"),
                                           "toml": config_text}}
        self.recorder = Recorder(record_dir, rig, rotate_bytes, chunk_bytes,
                                 self._standing) if record_dir else None
        self._next_recording_check = 0.0
        self._said_off = False  # one event per outage, not one a second
        self.session = None
        self._pubs: dict[str, Any] = {}
        self._declared: list[Any] = []  # the liveliness token and the queryables
        self._last: dict[str, Any] | None = None
        self._lost_reported = 0
        self._gains_version = -1
        self._tau_inv = 0.0  # the running gains', for /status (a line to plot x'Px against)
        # What the queryables answer: None until there is something (a reply_err then).
        self._replies: dict[str, bytes | None] = {
            "status": None, "gains": None, "config": schema.encode(self._standing["rtctl.config"])}
        self._next_status = 0.0
        # Loop time → wall time, for MCAP log times (Foxglove shows wall clock).
        self._wall_minus_loop: float | None = None
        self._zenoh_config: str | None = None
        self._next_zenoh_try = 0.0
        if zenoh_config is not None:
            import zenoh
            try:
                zenoh.Config.from_json5(zenoh_config)
            except zenoh.ZError as exc:  # a bad config is not retried: it stays bad
                log.error("Zenoh not started, its config is refused (%s): recording only",
                          keyspace.reason(exc))
            else:
                self._zenoh_config = zenoh_config
                self._keep_zenoh()

    def _keep_zenoh(self) -> None:
        """Open the session, or, while the router cannot be reached, try again every
        keyspace.RETRY_S (it says so once); the session reconnects by itself after that."""
        now = time.monotonic()
        if self.session is not None or self._zenoh_config is None or now < self._next_zenoh_try:
            return
        import zenoh
        said = self._next_zenoh_try > 0  # "no Zenoh yet" once, not every RETRY_S
        self._next_zenoh_try = now + keyspace.RETRY_S
        try:
            self.session = zenoh.open(zenoh.Config.from_json5(self._zenoh_config))
        except zenoh.ZError as exc:
            if not said:
                log.info("event=zenoh: no Zenoh yet (%s): recording goes on; tried again "
                            "every %g s", keyspace.reason(exc), keyspace.RETRY_S)
            return
        base = keyspace.rig_key(self.rig)
        for topic in keyspace.TOPICS:
            self._pubs[topic] = self.session.declare_publisher(
                f"{base}/{topic}", encoding=keyspace.encoding(topic))
        # The token last: whoever sees the rig appear can query it at once.
        self._declared = [self.session.declare_queryable(f"{base}/{name}", self._answer(name))
                          for name in keyspace.QUERYABLES]
        self._declared.append(self.session.liveliness().declare_token(base))
        log.info("event=zenoh: Zenoh reached: publishing as %s", base)

    def _answer(self, name: str):
        """A queryable's callback (a Zenoh thread): the newest `name`, on its concrete key."""
        key = f"{keyspace.rig_key(self.rig)}/{name}"

        def reply(query) -> None:
            payload = self._replies[name]
            if payload is None:
                query.reply_err(schema.encode({"error": f"{key}: none yet"}),
                                encoding=keyspace.encoding(name))
            else:
                query.reply(key, payload, encoding=keyspace.encoding(name))
        return reply

    # -- the work --------------------------------------------------------------------------
    def step(self) -> int:
        """Take what the ring has, send and record it; returns how many records."""
        self._keep_zenoh()
        recs = self.reader.read()
        if self.reader.lost > self._lost_reported:
            self._event(time.time() - (self._wall_minus_loop or 0.0), "dropped",
                        f"{self.reader.lost - self._lost_reported} cycle record(s) lost: "
                        "telemetry fell behind the loop")
            self._lost_reported = self.reader.lost
        if len(recs) == 0:
            return 0
        if self._wall_minus_loop is None:
            self._wall_minus_loop = time.time() - float(recs[-1]["t_s"])
        self._keep_recording(float(recs[-1]["t_s"]))
        rows = schema.rows(recs, self._wall_minus_loop)
        self._events_of(rows)
        if self._pubs or (self.recorder is not None and self.recorder.is_open):
            states = [schema.state(r) for r in rows]
            commands = [schema.command(r) for r in rows]
            timings = [schema.timing(r) for r in rows]
            self._record(rows, states, commands, timings)
            for topic, batch in (("state", states), ("command", commands), ("timing", timings)):
                self._publish_batches(topic, batch)
        self._last = rows[-1]
        now = time.monotonic()
        if now >= self._next_status:
            self._next_status = now + self.status_period
            self._publish_status(recs)
        return len(recs)

    def _events_of(self, recs: list[dict[str, Any]]) -> None:
        prev = self._last
        for r in recs:
            if prev is not None and r["mode"] != prev["mode"]:
                cause = schema.cause_name(r["cause"])
                text = (f"mode {schema.mode_name(prev['mode'])} -> {schema.mode_name(r['mode'])}"
                        + (f" ({cause})" if cause != "NONE" else ""))
                self._event(r["t_s"], "fault" if r["mode"] == 4 else "mode", text)
            if int(r["gains_version"]) != self._gains_version:
                self._gains_changed(r)
            prev = r

    def _gains_changed(self, r: dict[str, Any]) -> None:
        version = int(r["gains_version"])
        before = self._gains_version
        self._gains_version = version
        path = next(iter(sorted(self.gains_dir.glob(f"{version:04d}-*.json"))), None)
        text = path.read_text() if path else ""
        msg = schema.gains(r["t_s"], r["utc_s"], version, text)  # the store's own file
        self._tau_inv = float(msg["tau_inv"])
        self._replies["gains"] = text.encode() if text else None
        self._safe_record("/gains", r["t_s"], msg)
        gains_meta = {"version": str(version), "id": msg["id"], "file": text}
        if self.recorder is not None and self.recorder.is_open:
            self.recorder.metadata("rtctl.gains", gains_meta)
        else:  # the next file to open writes it
            self._standing["rtctl.gains"] = gains_meta
        if before >= 0:
            self._event(r["t_s"], "gains", f"gains version {before} -> {version}")

    def _event(self, t_s: float, kind: str, text: str) -> None:
        msg = {"t_s": t_s, "utc_s": self._utc(t_s), "kind": kind, "text": text}
        # key=value first, as the daemon's own event lines (journald keeps them greppable)
        log.log(logging.WARNING if kind in ("recording", "dropped") else logging.INFO,
                "event=%s: %s", kind, text)
        if "events" in self._pubs:
            self._pubs["events"].put(schema.encode(msg))
        if self._safe_record("/events", t_s, msg):
            self._safe_record("/log", t_s, foxglove.log(self._ns(t_s), kind, text))

    def _record(self, recs: list[schema.Record], states: list[dict[str, Any]],
                commands: list[dict[str, Any]], timings: list[dict[str, Any]]) -> None:
        for r, st, cmd, tm in zip(recs, states, commands, timings, strict=True):
            t = r["t_s"]
            if not (self._safe_record("/state", t, st) and self._safe_record("/command", t, cmd)
                    and self._safe_record("/timing", t, tm)):
                return
            if r["seq"] % foxglove.SCENE_EVERY == 0:
                tf, scene = self.view.at(self._ns(t), r["seq"], r["x_c_m"], r["theta_rad"])
                if not (self._safe_record("/tf", t, tf) and self._safe_record("/scene", t, scene)):
                    return

    def _safe_record(self, topic: str, t_s: float, msg: Any) -> bool:
        """Record, or end the file readable (disk full, I/O error) and say so once."""
        if self.recorder is None or not self.recorder.is_open:
            return False
        try:
            self.recorder.write(topic, self._ns(t_s), msg)
            return True
        except OSError as exc:
            path = self.recorder.abort()
            self._next_recording_check = time.monotonic() + RECORDING_RETRY_S
            self._said_off = True
            self._event(t_s, "recording",
                        f"recording stopped: {exc.strerror or exc} ({path or self.recorder.dir}"
                        f"); the file is closed and readable; Zenoh goes on; a new file is "
                        f"tried every {RECORDING_RETRY_S:g} s")
            return False

    def start_recording(self, t_s: float = 0.0) -> str:
        """Open the first file; the line the daemon reads: where it records, or why not."""
        assert self.recorder is not None
        try:
            path = self.recorder.open()
        except OSError as exc:
            self._said_off = True
            self._next_recording_check = time.monotonic() + RECORDING_RETRY_S
            reason = f"{exc.strerror or exc} ({exc.filename or self.recorder.dir})"
            self._event(t_s, "recording", f"recording off: {reason}; the loop runs on; a "
                        f"new file is tried every {RECORDING_RETRY_S:g} s")
            return f"recording off: {reason}"
        return f"recording to {path}"

    def _keep_recording(self, t_s: float) -> None:
        """Once a second: a deleted file is replaced; a stopped recording tries a new file."""
        now = time.monotonic()
        if self.recorder is None or now < self._next_recording_check:
            return
        self._next_recording_check = now + RECORDING_RETRY_S
        if self.recorder.is_open:
            if not self.recorder.gone():
                return
            path = self.recorder.abort()
            self._event(t_s, "recording", f"recording file {path} was deleted (or its "
                        f"directory {self.recorder.dir}): starting a new one")
            self._said_off = False
        try:
            path = self.recorder.open()
        except OSError as exc:
            if not self._said_off:
                self._said_off = True
                self._event(t_s, "recording", f"recording stopped: cannot start a new file: "
                            f"{exc.strerror or exc} ({exc.filename or self.recorder.dir}); "
                            f"tried again every {RECORDING_RETRY_S:g} s")
            return
        self._said_off = False
        self._event(t_s, "recording", f"recording resumed to {path}")

    def _utc(self, t_s: float) -> float:
        return t_s + (self._wall_minus_loop or 0.0)

    def _ns(self, t_s: float) -> int:
        return int(self._utc(t_s) * 1e9)

    def _publish_batches(self, topic: str, msgs: list[dict[str, Any]]) -> None:
        """`{"records": [...]}`, `state_batch` messages each: 50 puts/s at 1 kHz, not 1000."""
        pub = self._pubs.get(topic)
        if pub is None:
            return
        for i in range(0, len(msgs), self.state_batch):
            pub.put(schema.encode({"records": msgs[i:i + self.state_batch]}))

    def _publish_status(self, recs: np.ndarray) -> None:
        r = recs[-1]
        wake, flags = recs["wake_error_us"], recs["flags"]
        t_s = float(r["t_s"])
        msg = {"t_s": t_s, "utc_s": self._utc(t_s), "rig": self.rig,
               "mode": schema.mode_name(r["mode"]), "cause": schema.cause_name(r["cause"]),
               "gains_version": int(r["gains_version"]),
               "cycles": int(r["seq"]), "late": int(np.count_nonzero(flags & FLAG_LATE)),
               "replies_crossed": int(np.count_nonzero(flags & FLAG_DRIVE_CROSSED)
                                      + np.count_nonzero(flags & FLAG_ENCODER_CROSSED)),
               "replies_missing": int(np.count_nonzero(flags & FLAG_DRIVE_MISSING)
                                      + np.count_nonzero(flags & FLAG_ENCODER_MISSING)),
               "cycles_with_replies_discarded": int(np.count_nonzero(flags & FLAG_DISCARDED)),
               "dropped_records": self.reader.lost,
               "wake_error_p50_us": float(np.percentile(wake, 50)),
               "wake_error_p99_us": float(np.percentile(wake, 99)),
               "x_c_m": float(r["x_c_m"]), "theta_rad": float(r["theta_rad"]),
               "torque_cmd_Nm": float(r["torque_cmd_Nm"]), "xPx": float(r["xPx"]),
               "tau_inv": self._tau_inv}
        self._replies["status"] = schema.encode(msg)
        if "status" in self._pubs:
            self._pubs["status"].put(self._replies["status"])
        self._safe_record("/status", t_s, msg)

    def close(self) -> None:
        self.step()
        if self.recorder is not None and self.recorder.is_open:
            try:
                self.recorder.close()
            except OSError as exc:  # the summary did not fit: ended at its last whole write
                log.warning("event=recording: closing %s: %s; the file ends at its last "
                            "whole write", self.recorder.path, exc.strerror or exc)
        if self.session is not None:  # the token goes with it: watchers see the rig leave
            self.session.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="rtctl-telemetry", description=__doc__)
    p.add_argument("--ring", required=True, help="shared-memory name of the loop's ring")
    p.add_argument("--rig", required=True)
    p.add_argument("--gains-dir", type=Path, required=True)
    p.add_argument("--zenoh-config", help="json5 file, or inline json5; none: no Zenoh")
    p.add_argument("--record-dir", type=Path, help="MCAP directory; none: no recording")
    # The daemon passes its [telemetry] (with what it changed in memory); the defaults are
    # the config's own, declared once there.
    t = TelemetryParams()
    p.add_argument("--state-batch", type=int, default=t.state_batch)
    p.add_argument("--status-hz", type=float, default=t.status_hz)
    p.add_argument("--rotate-mb", type=float, default=t.rotate_mb)
    p.add_argument("--chunk-kb", type=float, default=t.chunk_kb)
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING"])
    p.add_argument("--slowdown", type=float, default=1.0,
                   help="the loop's wall s per plant s: the ring is polled every 10 ms and "
                        "status sent at --status-hz, both of plant time")
    p.add_argument("--config", type=Path, help="the daemon's rig config (default: rig.toml):"
                   " the 3D scene's sizes, and a metadata record of the recording")
    p.add_argument("--skip-backlog", action="store_true",
                   help="start at the ring's head (a restart after a crash)")
    args = p.parse_args(argv)
    setup_logging("rtctl-telemetry", args.log_level, journal_tag="telemetry: ")
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    ring = Ring.attach(args.ring)
    zenoh_text = None
    if args.zenoh_config is not None:
        text = str(args.zenoh_config)
        zenoh_text = text if text.lstrip().startswith("{") else read_bounded(
            text, MAX_ZENOH_CONFIG_BYTES, "a Zenoh config",
            lambda why: ConfigError(f"{text}: Zenoh config: {why}")).decode(errors="replace")
    tele = Telemetry(ring, args.rig, zenoh_text, args.record_dir, args.gains_dir,
                     args.state_batch, args.status_hz / args.slowdown,
                     int(args.rotate_mb * 2**20),
                     int(args.chunk_kb * 2**10), skip_backlog=args.skip_backlog,
                     config=load_config(args.config))
    if tele.recorder is not None:
        print(tele.start_recording(), flush=True)
    daemon_pid = os.getppid()
    while not stop.is_set():
        if tele.step() == 0:
            if os.getppid() != daemon_pid:  # orphaned: the daemon died without stopping us
                log.warning("the daemon (pid %d) is gone: closing the recording", daemon_pid)
                break
            stop.wait(POLL_S * args.slowdown)
    tele.close()
    ring.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
