"""Foxglove's own messages for a recording: the rig as a 3D scene, events as its Log.

The schemas are Foxglove's (`foxglove-schemas-protobuf`), registered in the MCAP with the
file descriptors `mcap-protobuf-support` builds, so that Foxglove draws its 3D and Log
panels without set-up. The scene is in the rig's frame ("rig": x along the track, z up),
drawn from the loop's estimate x̂ at a decimated rate by the telemetry process.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.timestamp_pb2 import Timestamp

FRAME = "rig"
# Foxglove's messages by topic, for the recorder's schemas.
MESSAGES = {"/scene": SceneUpdate, "/log": Log}
# Event kinds → Log levels: what `journalctl -p` would call them.
LEVELS = {"fault": Log.Level.ERROR, "recording": Log.Level.WARNING,
          "dropped": Log.Level.WARNING}
SCENE_EVERY = 20  # cycles: 50 Hz of plant time at 1 kHz

_GREY, _RED, _YELLOW = Color(r=0.6, g=0.6, b=0.6, a=1), Color(r=0.9, g=0.1, b=0.1, a=1), \
    Color(r=0.95, g=0.8, b=0.1, a=1)
_BLUE, _GREEN = Color(r=0.2, g=0.4, b=0.9, a=1), Color(r=0.1, g=0.7, b=0.3, a=1)
_UPRIGHT = Quaternion(x=0, y=0, z=0, w=1)


@dataclass(frozen=True)
class Geometry:
    """The rig's sizes (m): the track's half length, the supervisor's soft and hard limits,
    the stick's length."""

    track_half_m: float
    soft_m: float
    hard_m: float
    stick_m: float


def _stamp(t_ns: int) -> Timestamp:
    return Timestamp(seconds=t_ns // 1_000_000_000, nanos=t_ns % 1_000_000_000)


def _cube(x: float, z: float, size: tuple[float, float, float], color: Color) -> CubePrimitive:
    return CubePrimitive(pose=Pose(position=Vector3(x=x, y=0, z=z), orientation=_UPRIGHT),
                         size=Vector3(x=size[0], y=size[1], z=size[2]), color=color)


def _marks(x: float, color: Color) -> LinePrimitive:
    """Two vertical marks at ±x: a limit on the track."""
    return LinePrimitive(type=LinePrimitive.Type.LINE_LIST, thickness=0.004, color=color,
                         pose=Pose(position=Vector3(x=0, y=0, z=0), orientation=_UPRIGHT),
                         points=[Point3(x=s * x, y=0, z=z) for s in (1, -1) for z in (0, 0.06)])


def scene(t_ns: int, g: Geometry, x_c_m: float, theta_rad: float) -> SceneUpdate:
    """The rig at one instant: platform and track (with its limits), cart, stick."""
    L = g.track_half_m
    top = Point3(x=x_c_m + g.stick_m * math.sin(theta_rad), y=0,
                 z=0.03 + g.stick_m * math.cos(theta_rad))
    rig = SceneEntity(
        timestamp=_stamp(t_ns), frame_id=FRAME, id="rig", frame_locked=True,
        cubes=[_cube(0, -0.03, (2 * L + 0.1, 0.3, 0.02), _GREY),  # the platform
               _cube(0, -0.01, (2 * L, 0.02, 0.02), _GREY),  # the track
               _cube(x_c_m, 0.01, (0.05, 0.05, 0.04), _BLUE)],  # the cart
        lines=[_marks(g.soft_m, _YELLOW), _marks(g.hard_m, _RED), _marks(L, _GREY),
               LinePrimitive(type=LinePrimitive.Type.LINE_STRIP, thickness=0.01, color=_GREEN,
                             pose=Pose(position=Vector3(x=0, y=0, z=0), orientation=_UPRIGHT),
                             points=[Point3(x=x_c_m, y=0, z=0.03), top])])  # the stick
    return SceneUpdate(entities=[rig])


def log(t_ns: int, kind: str, text: str) -> Log:
    """An event as Foxglove's Log line, with its level."""
    return Log(timestamp=_stamp(t_ns), level=LEVELS.get(kind, Log.Level.INFO),
               message=text, name=f"rtctl.{kind}")
