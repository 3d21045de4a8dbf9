"""The words runtime, telemetry and the tools share: the supervisor's modes and causes,
as the loop writes them into the ring and every message names them (DESIGN.md §5).
Below both runtime and telemetry: it imports nothing of rtctl's."""

from __future__ import annotations

from enum import IntEnum


class Mode(IntEnum):
    IDLE = 0
    ARMED = 1
    RUNNING = 2
    STOPPING = 3
    FAULT = 4


class Cause(IntEnum):
    NONE = 0
    SOFT_TRACK = 1
    HARD_TRACK = 2
    STICK_ANGLE = 3
    ENCODER_STALE = 4
    ENCODER_IMPLAUSIBLE = 5
    DRIVE_FAULT = 6
    HEARTBEAT_LOST = 7
    EMCY = 8
    OVERRUN = 9
    LEFT_CERTIFIED_SET = 10
    DRIVE_NOT_ENABLED = 11
    MODEL_MISMATCH = 12
    TORQUE_TRACKING = 13


DESCRIPTIONS = {
    Cause.NONE: "no fault",
    Cause.SOFT_TRACK: "soft track limit: |x_c| at or predicted past the soft limit",
    Cause.HARD_TRACK: "hard track limit: |x_c| at the hard limit",
    Cause.STICK_ANGLE: "stick angle beyond the limit",
    Cause.ENCODER_STALE: "encoder stale: TPDO missing several cycles in a row",
    Cause.ENCODER_IMPLAUSIBLE: "encoder implausible: a jump faster than any motion of the rig",
    Cause.DRIVE_FAULT: "drive fault: statusword fault bit, or the drive left OPERATION ENABLED",
    Cause.HEARTBEAT_LOST: "heartbeat lost from the drive or the encoder",
    Cause.EMCY: "EMCY received",
    Cause.OVERRUN: "loop overrun streak",
    Cause.LEFT_CERTIFIED_SET: "left the certified set x'Px <= 1 for too long",
    Cause.DRIVE_NOT_ENABLED: "the drive did not reach OPERATION ENABLED when armed",
    Cause.MODEL_MISMATCH: "model mismatch: the readings persistently off the observer's "
                          "prediction (a wrong scale or sign, a slipping coupling, a wrong "
                          "model)",
    Cause.TORQUE_TRACKING: "torque tracking: the drive's torque actual 0x6077 persistently off "
                           "the torque sent (the drive limiting, derating, or not applying it)",
}
