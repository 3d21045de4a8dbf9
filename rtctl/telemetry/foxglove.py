"""Foxglove's own messages for a recording and the live view: the rig as a 3D scene with
its frames, events as its Log.

The schemas are Foxglove's (`foxglove-schemas-protobuf`), registered with the file
descriptors `mcap-protobuf-support` builds, so that Foxglove draws its 3D and Log panels
without set-up. The frames (`/tf`): world → platform (the platform's pose, from the profile
the rig runs) → track → cart (x̂_c along the track) → stick (θ̂ about the y axis; x along
the track, z up). The scene's entities are locked to those frames; the platform is drawn in
the world frame at its pose, so `/scene` alone shows it move too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.timestamp_pb2 import Timestamp

from rtctl.config import ConfigError, RigConfig
from rtctl.platform import PlatformProfile, Sinusoid, platform_profile

WORLD, PLATFORM, TRACK, CART, STICK = "world", "platform", "track", "cart", "stick"
# Foxglove's messages by topic, for the recorder's and the live server's schemas.
MESSAGES = {"/scene": SceneUpdate, "/tf": FrameTransforms, "/log": Log}
# Event kinds → Log levels: what `journalctl -p` would call them.
LEVELS = {"fault": Log.Level.ERROR, "recording": Log.Level.WARNING,
          "dropped": Log.Level.WARNING}
SCENE_EVERY = 20  # cycles: 50 Hz of plant time at 1 kHz
PLATFORM_THICK_M, TRACK_THICK_M, CART_TALL_M = 0.02, 0.02, 0.04

_GREY, _RED, _YELLOW = Color(r=0.6, g=0.6, b=0.6, a=1), Color(r=0.9, g=0.1, b=0.1, a=1), \
    Color(r=0.95, g=0.8, b=0.1, a=1)
_BLUE, _GREEN = Color(r=0.2, g=0.4, b=0.9, a=1), Color(r=0.1, g=0.7, b=0.3, a=1)
_UPRIGHT = Quaternion(x=0, y=0, z=0, w=1)
_ORIGIN = Pose(position=Vector3(x=0, y=0, z=0), orientation=_UPRIGHT)


@dataclass(frozen=True)
class Geometry:
    """The rig's sizes (m): the track's half length, the supervisor's soft and hard limits,
    the stick's length."""

    track_half_m: float
    soft_m: float
    hard_m: float
    stick_m: float


@dataclass(frozen=True)
class Instant:
    """What one picture of the rig shows: the platform's pose x_p, z_p (m, in the world),
    the cart's x̂_c (m, along the track) and the stick's θ̂ (rad, from upright)."""

    t_ns: int
    x_p_m: float
    z_p_m: float
    x_c_m: float
    theta_rad: float


@dataclass(frozen=True)
class RigView:
    """How a rig is drawn: its sizes, the platform profile it runs, its loop rate (a
    record's `seq` / rate is its plant time since the loop started: the profile's clock)."""

    geometry: Geometry
    profile: PlatformProfile
    rate_hz: float

    @classmethod
    def of(cls, cfg: RigConfig) -> RigView:
        """The config's; a profile file that cannot be read now leaves the platform at its
        mean pose (the daemon checked the file when it started: the picture is no reason
        to stop)."""
        try:
            profile = platform_profile(cfg.sim.platform_profile, cfg.platform,
                                       cfg.sim.platform_scale)
        except ConfigError:
            profile = Sinusoid(cfg.platform, scale=0.0)
        return cls(Geometry(cfg.plant.track_half_length_m, cfg.supervisor.soft_track_m,
                            cfg.supervisor.hard_track_m, 2 * cfg.plant.stick_half_length_m),
                   profile, cfg.control.rate_hz)

    def at(self, t_ns: int, seq: int, x_c_m: float, theta_rad: float
           ) -> tuple[FrameTransforms, SceneUpdate]:
        """`/tf` and `/scene` for one cycle's record."""
        x_p, z_p = self.profile.position(seq / self.rate_hz)
        instant = Instant(t_ns, x_p, z_p, x_c_m, theta_rad)
        return transforms(instant), scene(self.geometry, instant)


def _stamp(t_ns: int) -> Timestamp:
    return Timestamp(seconds=t_ns // 1_000_000_000, nanos=t_ns % 1_000_000_000)


def _cube(x: float, z: float, size: tuple[float, float, float], color: Color) -> CubePrimitive:
    return CubePrimitive(pose=Pose(position=Vector3(x=x, y=0, z=z), orientation=_UPRIGHT),
                         size=Vector3(x=size[0], y=size[1], z=size[2]), color=color)


def _marks(x: float, color: Color) -> LinePrimitive:
    """Two vertical marks at ±x: a limit on the track."""
    return LinePrimitive(type=LinePrimitive.Type.LINE_LIST, thickness=0.004, color=color,
                         pose=_ORIGIN,
                         points=[Point3(x=s * x, y=0, z=z) for s in (1, -1) for z in (0, 0.06)])


def _entity(t_ns: int, frame: str, name: str = "", **parts) -> SceneEntity:
    return SceneEntity(timestamp=_stamp(t_ns), frame_id=frame, id=name or frame,
                       frame_locked=True, **parts)


def scene(g: Geometry, at: Instant) -> SceneUpdate:
    """The rig at one instant: the platform (in the world, at its pose), the track with its
    limits, the cart and the stick, each in its own frame (`transforms`)."""
    L, t = g.track_half_m, at.t_ns
    platform = _cube(at.x_p_m, at.z_p_m - PLATFORM_THICK_M / 2,
                     (2 * L + 0.1, 0.3, PLATFORM_THICK_M), _GREY)
    stick = LinePrimitive(type=LinePrimitive.Type.LINE_STRIP, thickness=0.01, color=_GREEN,
                          pose=_ORIGIN, points=[Point3(x=0, y=0, z=0),
                                                Point3(x=0, y=0, z=g.stick_m)])
    return SceneUpdate(entities=[
        _entity(t, WORLD, PLATFORM, cubes=[platform]),
        _entity(t, TRACK, cubes=[_cube(0, -TRACK_THICK_M / 2, (2 * L, 0.02, TRACK_THICK_M),
                                        _GREY)],
                lines=[_marks(g.soft_m, _YELLOW), _marks(g.hard_m, _RED), _marks(L, _GREY)]),
        _entity(t, CART, cubes=[_cube(0, CART_TALL_M / 2, (0.05, 0.05, CART_TALL_M), _BLUE)]),
        _entity(t, STICK, lines=[stick])])


def _transform(t_ns: int, parent: str, child: str, x: float, z: float,
               about_y_rad: float = 0.0) -> FrameTransform:
    return FrameTransform(timestamp=_stamp(t_ns), parent_frame_id=parent, child_frame_id=child,
                          translation=Vector3(x=x, y=0, z=z),
                          rotation=Quaternion(x=0, y=math.sin(about_y_rad / 2), z=0,
                                              w=math.cos(about_y_rad / 2)))


def transforms(at: Instant) -> FrameTransforms:
    """The frames at one instant: world → platform → track → cart → stick."""
    t = at.t_ns
    return FrameTransforms(transforms=[
        _transform(t, WORLD, PLATFORM, at.x_p_m, at.z_p_m),
        _transform(t, PLATFORM, TRACK, 0.0, TRACK_THICK_M),
        _transform(t, TRACK, CART, at.x_c_m, 0.0),
        # θ > 0 tilts the stick's top towards +x: a rotation about +y.
        _transform(t, CART, STICK, 0.0, CART_TALL_M, at.theta_rad)])


def log(t_ns: int, kind: str, text: str) -> Log:
    """An event as Foxglove's Log line, with its level."""
    return Log(timestamp=_stamp(t_ns), level=LEVELS.get(kind, Log.Level.INFO),
               message=text, name=f"rtctl.{kind}")
