"""Pose samples as Foxglove's well-known messages (protobuf, from ``foxglove-sdk``), for the live server and MCAP.

Frames: ``ring`` (the base, fixed) and ``helmet`` (the pose's child). Foxglove's 3D panel works in metres, so every
position here is in metres (the wire contract's mm / 1000). Topics, under ``/stringpose/<rig>``:

* ``pose``       foxglove.PoseInFrame    helmet in ring, valid samples only
* ``tf``         foxglove.FrameTransforms ring -> helmet, valid samples only
* ``scene``      foxglove.SceneUpdate    the ring's and helmet's attachment points and outlines (fixed, from the
                                         active geometry) and the six strings B_i -> X*H_i (from the pose)
* ``sample``     JSON (schema SAMPLE_SCHEMA) every sample: seq, valid, flags and their names, residual, lengths
* ``status``     JSON, the core's status message as it came (rate, lateness, missed ticks, board link, ...)
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Any

import numpy as np
from foxglove.messages import (
    Color,
    FrameTransform,
    FrameTransforms,
    LinePrimitive,
    LinePrimitiveLineType,
    Point3,
    Pose,
    PoseInFrame,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    Timestamp,
    Vector3,
)

from stringpose_client.messages import PoseSample, flag_names

from ..kinematics.rotations import matrix_from_quat_wxyz


@lru_cache(maxsize=4096)
def _names(flags: int) -> tuple[str, ...]:
    """flag_names, cached: a few distinct flag words recur at 1 kHz"""
    return tuple(flag_names(flags))


RING_FRAME, HELMET_FRAME = "ring", "helmet"
_IDENTITY = Pose(position=Vector3(x=0.0, y=0.0, z=0.0), orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))
RING_COLOR = Color(r=0.55, g=0.6, b=0.7, a=1.0)
HELMET_COLOR = Color(r=0.95, g=0.7, b=0.2, a=1.0)
STRING_COLOR = Color(r=0.2, g=0.85, b=0.35, a=1.0)
INVALID_COLOR = Color(r=0.9, g=0.15, b=0.15, a=1.0)

SAMPLE_SCHEMA: dict[str, Any] = {
    "title": "stringpose.PoseSampleQuality",
    "type": "object",
    "properties": {
        "seq": {"type": "integer"},
        "t_ns": {"type": "integer", "description": "the core's wall clock at the board reply, ns"},
        "valid": {"type": "boolean"},
        "flags": {"type": "integer"},
        "flag_names": {"type": "array", "items": {"type": "string"}},
        "residual_mm": {"type": "number"},
        "iterations": {"type": "integer"},
        "lengths_mm": {"type": "array", "items": {"type": "number"}},
        "pos_mm": {"type": "array", "items": {"type": "number"}},
        "euler_zyx_deg": {"type": "array", "items": {"type": "number"}},
        "calibration": {"type": "string"},
    },
}
STATUS_SCHEMA: dict[str, Any] = {"title": "stringpose.Status", "type": "object"}


def timestamp(t_ns: int) -> Timestamp:
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return Timestamp(sec=sec, nsec=nsec)


def _translation_m(s: PoseSample) -> Vector3:
    return Vector3(x=s.pos_mm[0] / 1000.0, y=s.pos_mm[1] / 1000.0, z=s.pos_mm[2] / 1000.0)


def _rotation_q(s: PoseSample) -> Quaternion:
    w, x, y, z = s.quat_wxyz
    return Quaternion(x=x, y=y, z=z, w=w)


def _pose_m(s: PoseSample) -> Pose:
    return Pose(position=_translation_m(s), orientation=_rotation_q(s))


def pose_in_frame(s: PoseSample) -> PoseInFrame:
    """The helmet in the ring frame; only for a valid sample."""
    if not s.valid:
        raise ValueError(f"sample {s.seq} is not valid: it has no pose to show")
    return PoseInFrame(timestamp=timestamp(s.t_ns), frame_id=RING_FRAME, pose=_pose_m(s))


def frame_transforms(s: PoseSample) -> FrameTransforms:
    if not s.valid:
        raise ValueError(f"sample {s.seq} is not valid: it has no transform")
    tf = FrameTransform(timestamp=timestamp(s.t_ns), parent_frame_id=RING_FRAME, child_frame_id=HELMET_FRAME,
                        translation=_translation_m(s), rotation=_rotation_q(s))  # fmt: skip
    return FrameTransforms(transforms=[tf])


def sample_json(s: PoseSample) -> dict[str, Any]:
    return {
        "seq": s.seq,
        "t_ns": s.t_ns,
        "valid": s.valid,
        "flags": s.flags,
        "flag_names": list(_names(s.flags)),
        "residual_mm": s.residual_mm,
        "iterations": s.iterations,
        "lengths_mm": list(s.lengths_mm),
        "pos_mm": list(s.pos_mm),
        "euler_zyx_deg": [math.degrees(a) for a in s.euler_zyx_rad],
        "calibration": s.calibration,
    }


def _points_m(points_mm: np.ndarray) -> list[Point3]:
    return [Point3(x=float(p[0]) / 1000.0, y=float(p[1]) / 1000.0, z=float(p[2]) / 1000.0) for p in points_mm]


def _spheres(points_mm: np.ndarray, color: Color, size_m: float = 0.008) -> list[SpherePrimitive]:
    out = []
    for p in np.asarray(points_mm, dtype=float) / 1000.0:
        pose = Pose(position=Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                    orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))  # fmt: skip
        out.append(SpherePrimitive(pose=pose, size=Vector3(x=size_m, y=size_m, z=size_m), color=color))
    return out


def rig_scene(base_mm: np.ndarray, helmet_mm: np.ndarray, t_ns: int) -> SceneUpdate:
    """The fixed part: ring attachment points and outline (frame ring), helmet points and outline (frame helmet)."""
    ts = timestamp(t_ns)
    ring = SceneEntity(
        timestamp=ts,
        frame_id=RING_FRAME,
        id="ring",
        frame_locked=True,
        spheres=_spheres(base_mm, RING_COLOR),
        lines=[
            LinePrimitive(
                type=LinePrimitiveLineType.LineLoop,
                pose=_IDENTITY,
                thickness=3.0,
                scale_invariant=True,
                points=_points_m(base_mm),
                color=RING_COLOR,
            )
        ],
    )
    helmet = SceneEntity(timestamp=ts, frame_id=HELMET_FRAME, id="helmet", frame_locked=True,
                         spheres=_spheres(helmet_mm, HELMET_COLOR),
                         lines=[LinePrimitive(type=LinePrimitiveLineType.LineLoop, pose=_IDENTITY, thickness=3.0,
                                              scale_invariant=True, points=_points_m(helmet_mm),
                                              color=HELMET_COLOR)])  # fmt: skip
    return SceneUpdate(entities=[ring, helmet])


def strings_scene(base_mm: np.ndarray, helmet_mm: np.ndarray, s: PoseSample) -> SceneUpdate:
    """The six strings B_i -> T*H_i in the ring frame, drawn red when the sample is invalid (then from the last
    pose the core gave, which is not trusted: the colour says so)."""
    q = np.asarray(s.quat_wxyz, dtype=float)
    if not float(np.linalg.norm(q)) > 0:
        q = np.array([1.0, 0.0, 0.0, 0.0])
    tips = helmet_mm @ matrix_from_quat_wxyz(q).T + np.asarray(s.pos_mm, dtype=float)
    pts = np.empty((12, 3))
    pts[0::2], pts[1::2] = base_mm, tips
    line = LinePrimitive(type=LinePrimitiveLineType.LineList, pose=_IDENTITY, thickness=2.0, scale_invariant=True,
                         points=_points_m(pts), color=STRING_COLOR if s.valid else INVALID_COLOR)  # fmt: skip
    ent = SceneEntity(timestamp=timestamp(s.t_ns), frame_id=RING_FRAME, id="strings", frame_locked=True, lines=[line])
    return SceneUpdate(entities=[ent])
