"""The messages telemetry sends, as JSON Schema: one definition for Zenoh and for MCAP.

Foxglove decodes MCAP channels with `jsonschema` schemas and `json` messages, and plots any
numeric field; the same JSON objects go out on Zenoh (state, command and timing in batches).
Every message has two times: `t_s`, the loop's clock (CLOCK_MONOTONIC, or k·T in lockstep:
intervals), and `utc_s`, the same instant as UTC seconds since the epoch (the telemetry
process's wall clock at its first record, plus loop time since: dates).
"""

from __future__ import annotations

import datetime
import json
import math
from typing import Any

import numpy as np

from rtctl.ring import (
    FLAG_DISCARDED,
    FLAG_DRIVE_CROSSED,
    FLAG_DRIVE_MISSING,
    FLAG_ENCODER_CROSSED,
    FLAG_ENCODER_MISSING,
    FLAG_LATE,
    FLAG_SATURATED,
)
from rtctl.vocabulary import Cause, Mode


def _field(kind: str, description: str) -> dict[str, str]:
    return {"type": kind, "description": description}


def number(d: str) -> dict[str, str]:
    return _field("number", d)


def integer(d: str) -> dict[str, str]:
    return _field("integer", d)


def string(d: str) -> dict[str, str]:
    return _field("string", d)


def boolean(d: str) -> dict[str, str]:
    return _field("boolean", d)


def _object(title: str, description: str, props: dict[str, Any]) -> dict[str, Any]:
    props = {"t_s": number("the loop's clock, s: CLOCK_MONOTONIC on a rig (k*T in lockstep); "
                        "for intervals"),
             "utc_s": number("the same instant, UTC s since the epoch; for dates"), **props}
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title,
            "description": description, "type": "object", "properties": props,
            "required": sorted(props)}


SEQ = integer("the loop's cycle number, from 1; / [control] rate_hz: plant time since start")
MODE = string("IDLE, ARMED, RUNNING, STOPPING or FAULT (rtctl.vocabulary.Mode)")
CAUSE = string("why the last trip happened, NONE if none (rtctl.vocabulary.Cause)")
SCHEMAS: dict[str, dict[str, Any]] = {
    "rtctl.State": _object("rtctl.State", "one cycle's state estimate and readings", {
        "seq": SEQ, "x_c_m": number("cart position estimate, m from the track's centre"),
        "xdot_c_mps": number("cart velocity estimate, m/s"),
        "theta_rad": number("stick angle estimate, rad from upright, + towards +x"),
        "thetadot_radps": number("stick rate estimate, rad/s"),
        "x_c_measured_m": number("cart position as the drive's encoder read it, m"),
        "theta_measured_rad": number("stick angle as its encoder read it, rad"),
        "xPx": number("x'Px of the estimate: 1 is the certified set's edge"),
        "mode": MODE, "cause": CAUSE}),
    "rtctl.Command": _object("rtctl.Command", "one cycle's torque", {
        "seq": SEQ, "u_Nm": number("the control law's torque u = Kx, N*m"),
        "excitation_Nm": number("identification excitation added, N*m (0 without)"),
        "torque_cmd_Nm": number("torque sent to the drive (0x6071), after limits, N*m"),
        "torque_actual_Nm": number("torque the drive reported (0x6077), N*m"),
        "controlword": integer("CiA 402 controlword sent (0x6040)"),
        "statusword": integer("CiA 402 statusword read (0x6041)"),
        "saturated": boolean("the torque limit cut u")}),
    "rtctl.Timing": _object("rtctl.Timing", "one cycle's timing", {
        "seq": SEQ, "wake_error_us": number("wake-up after the cycle's deadline, us"),
        "sync_to_tpdo_us": number("SYNC sent to the last TPDO read, us"),
        "compute_us": number("the update (estimate, supervisor, u), us"),
        "send_us": number("writing the RPDO, us"),
        "late": boolean("the cycle missed its deadline"),
        "drive_tpdo_missing": boolean("no drive TPDO for this SYNC"),
        "encoder_tpdo_missing": boolean("no encoder TPDO for this SYNC"),
        "drive_reply_crossed": boolean("the drive's reply came in the next cycle"),
        "encoder_reply_crossed": boolean("the encoder's reply came in the next cycle"),
        "reply_discarded": boolean("a reply was discarded (stale or duplicated)")}),
    "rtctl.Event": _object("rtctl.Event", "something that happened", {
        "kind": string("mode, fault, gains, dropped or recording"),
        "text": string("what, in words")}),
    "rtctl.Status": _object("rtctl.Status", "the rig at status_hz; counts over the "
                            "cycles since the previous telemetry read (about 10 ms)", {
        "rig": string("[rig] name"), "mode": MODE, "cause": CAUSE,
        "gains_version": integer("the gain store's running version"),
        "cycles": integer("cycles run (the newest seq)"), "late": integer("late cycles"),
        "replies_crossed": integer("replies that came a cycle late"),
        "replies_missing": integer("TPDOs missing"),
        "cycles_with_replies_discarded": integer("cycles with a reply discarded"),
        "dropped_records": integer("cycle records telemetry lost, since it started"),
        "wake_error_p50_us": number("median wake-up error, us"),
        "wake_error_p99_us": number("99th percentile wake-up error, us"),
        "x_c_m": number("cart position estimate, m"),
        "theta_rad": number("stick angle estimate, rad"),
        "torque_cmd_Nm": number("torque sent, N*m"), "xPx": number("x'Px of the estimate"),
        "tau_inv": number("the running gains' ultimate bound (x'Px <= tau_inv in steady "
                          "state); 0 before their file is read")}),
    "rtctl.Gains": _object("rtctl.Gains", "the running gain file, at each swap", {
        "version": integer("the gain store's version"), "id": string("name@sha256 (12 hex digits)"),
        "K": {"type": "array", "description": "the 1x4 gain, N*m per (m, m/s, rad, rad/s)"},
        "tau_inv": number("the ultimate bound: x'Px <= tau_inv in steady state"),
        "P": {"type": "array", "description": "the certificate's 4x4 Lyapunov matrix"},
        "file": string("the K.json text")}),
}
# Zenoh's batches (keyspace.SCHEMA_OF): `[telemetry] state_batch` records a message.
BATCHES: dict[str, dict[str, Any]] = {
    f"{name}Batch": {"$schema": "https://json-schema.org/draft/2020-12/schema",
                     "title": f"{name}Batch", "type": "object",
                     "description": f"[telemetry] state_batch {name} messages (20), oldest first",
                     "properties": {"records": {"type": "array", "items": SCHEMAS[name]}},
                     "required": ["records"]}
    for name in ("rtctl.State", "rtctl.Command", "rtctl.Timing")}
TOPICS = {"/state": "rtctl.State", "/command": "rtctl.Command", "/timing": "rtctl.Timing",
          "/events": "rtctl.Event", "/status": "rtctl.Status", "/gains": "rtctl.Gains"}


Record = dict[str, Any]  # one of `rows`, with its utc_s

_MODE_NAMES = {int(m): m.name for m in Mode}
_CAUSE_NAMES = {int(c): c.name for c in Cause}


def mode_name(v: int) -> str:
    return _MODE_NAMES[int(v)]


def cause_name(v: int) -> str:
    return _CAUSE_NAMES[int(v)]


def rows(recs: np.ndarray, utc_minus_loop_s: float) -> list[Record]:
    """Ring records as plain dicts of Python numbers, each with its `utc_s`: what the
    messages below are made of, converted once per batch (a numpy record costs ~0.3 us per
    field read)."""
    names = recs.dtype.names
    out = [dict(zip(names, t, strict=True)) for t in recs.tolist()]
    for r in out:
        r["utc_s"] = r["t_s"] + utc_minus_loop_s
    return out


def state(r: Record) -> dict[str, Any]:
    return {"seq": int(r["seq"]), "t_s": r["t_s"], "utc_s": r["utc_s"], "x_c_m": float(r["x_c_m"]),
            "xdot_c_mps": float(r["xdot_c_mps"]), "theta_rad": float(r["theta_rad"]),
            "thetadot_radps": float(r["thetadot_radps"]),
            "x_c_measured_m": float(r["x_c_measured_m"]),
            "theta_measured_rad": float(r["theta_measured_rad"]), "xPx": float(r["xPx"]),
            "mode": mode_name(r["mode"]), "cause": cause_name(r["cause"])}


def command(r: Record) -> dict[str, Any]:
    return {"seq": int(r["seq"]), "t_s": r["t_s"], "utc_s": r["utc_s"], "u_Nm": float(r["u_Nm"]),
            "excitation_Nm": float(r["excitation_Nm"]),
            "torque_cmd_Nm": float(r["torque_cmd_Nm"]),
            "torque_actual_Nm": float(r["torque_actual_Nm"]),
            "controlword": int(r["controlword"]), "statusword": int(r["statusword"]),
            "saturated": bool(r["flags"] & FLAG_SATURATED)}


def timing(r: Record) -> dict[str, Any]:
    return {"seq": int(r["seq"]), "t_s": r["t_s"], "utc_s": r["utc_s"],
            "wake_error_us": float(r["wake_error_us"]),
            "sync_to_tpdo_us": float(r["sync_to_tpdo_us"]), "compute_us": float(r["compute_us"]),
            "send_us": float(r["send_us"]), "late": bool(r["flags"] & FLAG_LATE),
            "drive_tpdo_missing": bool(r["flags"] & FLAG_DRIVE_MISSING),
            "encoder_tpdo_missing": bool(r["flags"] & FLAG_ENCODER_MISSING),
            "drive_reply_crossed": bool(r["flags"] & FLAG_DRIVE_CROSSED),
            "encoder_reply_crossed": bool(r["flags"] & FLAG_ENCODER_CROSSED),
            "reply_discarded": bool(r["flags"] & FLAG_DISCARDED)}


def gains(t_s: float, utc_s: float, version: int, text: str) -> dict[str, Any]:
    """The /gains message of gain-store version `version`, whose K.json is `text` ("" if
    none); ValueError if `text` is not a JSON object with an object as its certificate."""
    doc = json.loads(text) if text else {}
    cert = doc.get("certificate") or {} if isinstance(doc, dict) else None
    if not isinstance(cert, dict):
        raise ValueError("a gain file is a JSON object, and its certificate one too")
    return {"t_s": t_s, "utc_s": utc_s, "version": version,
            "id": f"{doc.get('name', '')}@{str(doc.get('sha256', ''))[:12]}",
            "K": doc.get("K", []), "tau_inv": cert.get("tau_inv", 0.0),
            "P": cert.get("P", []), "file": text}


def when(msg: dict[str, Any]) -> str:
    """A message's time as a person reads it: UTC (ISO 8601) and the loop's t_s; a message
    without a usable utc_s (an older rtctl's, or a forged one) by its t_s alone."""
    t = f"t={msg['t_s']:.3f} s"
    utc = msg.get("utc_s")
    if not isinstance(utc, int | float) or isinstance(utc, bool) or not math.isfinite(utc):
        return t
    try:
        at = datetime.datetime.fromtimestamp(utc, datetime.UTC)
    except (OverflowError, ValueError, OSError):  # beyond the years datetime holds
        return t
    return f"at {at.isoformat(timespec='milliseconds').replace('+00:00', 'Z')} ({t})"


_ENCODER = json.JSONEncoder(separators=(",", ":"))  # made once: json.dumps makes one a call


def encode(obj: Any) -> bytes:
    return _ENCODER.encode(obj).encode()
