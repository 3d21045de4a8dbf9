"""The messages telemetry sends, as JSON Schema: one definition for Zenoh and for MCAP.

Foxglove decodes MCAP channels with `jsonschema` schemas and `json` messages, and plots any
numeric field; the same JSON objects go out on Zenoh (the state topic batches them).
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from rtctl.runtime.supervisor import Cause, Mode
from rtctl.telemetry.ring import (
    FLAG_DISCARDED,
    FLAG_DRIVE_CROSSED,
    FLAG_DRIVE_MISSING,
    FLAG_ENCODER_CROSSED,
    FLAG_ENCODER_MISSING,
    FLAG_LATE,
    FLAG_SATURATED,
)

NUM, INT, STR = {"type": "number"}, {"type": "integer"}, {"type": "string"}


def _object(title: str, props: dict[str, Any]) -> dict[str, Any]:
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title,
            "type": "object", "properties": props, "required": sorted(props)}


SCHEMAS: dict[str, dict[str, Any]] = {
    "rtctl.State": _object("rtctl.State", {
        "seq": INT, "t_s": NUM, "x_c_m": NUM, "xdot_c_mps": NUM, "theta_rad": NUM,
        "thetadot_radps": NUM, "x_c_measured_m": NUM, "theta_measured_rad": NUM, "xPx": NUM,
        "mode": STR, "cause": STR}),
    "rtctl.Command": _object("rtctl.Command", {
        "seq": INT, "t_s": NUM, "u_Nm": NUM, "excitation_Nm": NUM, "torque_cmd_Nm": NUM,
        "torque_actual_Nm": NUM,
        "controlword": INT, "statusword": INT, "saturated": {"type": "boolean"}}),
    "rtctl.Timing": _object("rtctl.Timing", {
        "seq": INT, "t_s": NUM, "wake_error_us": NUM, "sync_to_tpdo_us": NUM,
        "compute_us": NUM, "send_us": NUM, "late": {"type": "boolean"},
        "drive_tpdo_missing": {"type": "boolean"}, "encoder_tpdo_missing": {"type": "boolean"},
        "drive_reply_crossed": {"type": "boolean"}, "encoder_reply_crossed": {"type": "boolean"},
        "reply_discarded": {"type": "boolean"}}),
    "rtctl.Event": _object("rtctl.Event", {"t_s": NUM, "kind": STR, "text": STR}),
    "rtctl.Status": _object("rtctl.Status", {
        "t_s": NUM, "rig": STR, "mode": STR, "cause": STR, "gains_version": INT,
        "cycles": INT, "late": INT, "replies_crossed": INT, "replies_missing": INT,
        "cycles_with_replies_discarded": INT, "dropped_records": INT, "wake_error_p50_us": NUM,
        "wake_error_p99_us": NUM, "x_c_m": NUM, "theta_rad": NUM, "torque_cmd_Nm": NUM,
        "xPx": NUM}),
    "rtctl.Gains": _object("rtctl.Gains", {
        "t_s": NUM, "version": INT, "id": STR, "K": {"type": "array"},
        "tau_inv": NUM, "P": {"type": "array"}, "file": STR}),
}
TOPICS = {"/state": "rtctl.State", "/command": "rtctl.Command", "/timing": "rtctl.Timing",
          "/events": "rtctl.Event", "/status": "rtctl.Status", "/gains": "rtctl.Gains"}


Record = np.void | dict[str, Any]  # a ring record, or one of `rows`

_MODE_NAMES = {int(m): m.name for m in Mode}
_CAUSE_NAMES = {int(c): c.name for c in Cause}


def mode_name(v: int) -> str:
    return _MODE_NAMES[int(v)]


def cause_name(v: int) -> str:
    return _CAUSE_NAMES[int(v)]


def rows(recs: np.ndarray) -> list[dict[str, Any]]:
    """Ring records as plain dicts of Python numbers: what the messages below are made
    of, converted once per batch (a numpy record costs ~0.3 us per field read)."""
    names = recs.dtype.names
    return [dict(zip(names, t, strict=True)) for t in recs.tolist()]


def state(r: Record) -> dict[str, Any]:
    return {"seq": int(r["seq"]), "t_s": float(r["t_s"]), "x_c_m": float(r["x_c_m"]),
            "xdot_c_mps": float(r["xdot_c_mps"]), "theta_rad": float(r["theta_rad"]),
            "thetadot_radps": float(r["thetadot_radps"]),
            "x_c_measured_m": float(r["x_c_measured_m"]),
            "theta_measured_rad": float(r["theta_measured_rad"]), "xPx": float(r["xPx"]),
            "mode": mode_name(r["mode"]), "cause": cause_name(r["cause"])}


def command(r: Record) -> dict[str, Any]:
    return {"seq": int(r["seq"]), "t_s": float(r["t_s"]), "u_Nm": float(r["u_Nm"]),
            "excitation_Nm": float(r["excitation_Nm"]),
            "torque_cmd_Nm": float(r["torque_cmd_Nm"]),
            "torque_actual_Nm": float(r["torque_actual_Nm"]),
            "controlword": int(r["controlword"]), "statusword": int(r["statusword"]),
            "saturated": bool(r["flags"] & FLAG_SATURATED)}


def timing(r: Record) -> dict[str, Any]:
    return {"seq": int(r["seq"]), "t_s": float(r["t_s"]),
            "wake_error_us": float(r["wake_error_us"]),
            "sync_to_tpdo_us": float(r["sync_to_tpdo_us"]), "compute_us": float(r["compute_us"]),
            "send_us": float(r["send_us"]), "late": bool(r["flags"] & FLAG_LATE),
            "drive_tpdo_missing": bool(r["flags"] & FLAG_DRIVE_MISSING),
            "encoder_tpdo_missing": bool(r["flags"] & FLAG_ENCODER_MISSING),
            "drive_reply_crossed": bool(r["flags"] & FLAG_DRIVE_CROSSED),
            "encoder_reply_crossed": bool(r["flags"] & FLAG_ENCODER_CROSSED),
            "reply_discarded": bool(r["flags"] & FLAG_DISCARDED)}


_ENCODER = json.JSONEncoder(separators=(",", ":"))  # made once: json.dumps makes one a call


def encode(obj: Any) -> bytes:
    return _ENCODER.encode(obj).encode()
