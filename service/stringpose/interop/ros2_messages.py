"""Pose samples as ROS 2 messages, serialized to CDR by rosbags (its Jazzy/Kilted typestore), never by hand.

* ``geometry_msgs/msg/PoseStamped``: frame ``ring`` (the helmet in the ring frame), stamp = the sample's wall clock
  ``t_ns``, position in metres (ROS's unit; the wire contract's is mm), orientation ``x, y, z, w``. Only valid
  samples become one.
* ``diagnostic_msgs/msg/DiagnosticArray``: one per sample, valid or not, with the same stamp, holding one
  ``DiagnosticStatus`` -- level OK (valid, no flag), WARN (valid, flagged: UNCALIBRATED, LATE, TARED, ...), ERROR
  (invalid), STALE (no sample for a while, sent by the bridge); ``message`` the flag names; ``values`` seq,
  valid, flags, calibration, t_mono_ns. Why this type: it is the standard ROS type for "is this measurement
  healthy and why not" (rqt_robot_monitor and the diagnostic aggregator read it), it has a header whose stamp
  pairs it with the pose, and it carries the flag names as text and the numbers as key/values without a custom
  message package that every ROS user would have to build.
"""

from __future__ import annotations

from functools import cache, lru_cache
from typing import Any

from rosbags.typesys import Stores, get_typestore

from stringpose_client.messages import INVALIDATING_FLAGS, PoseSample, flag_names


@lru_cache(maxsize=4096)
def _names(flags: int) -> tuple[str, ...]:
    """flag_names, cached: a few distinct flag words recur at 1 kHz"""
    return tuple(flag_names(flags))


POSE_TYPE = "geometry_msgs/msg/PoseStamped"
STATUS_TYPE = "diagnostic_msgs/msg/DiagnosticArray"
DISTROS = {"jazzy": Stores.ROS2_JAZZY, "kilted": Stores.ROS2_KILTED}
OK, WARN, ERROR, STALE = 0, 1, 2, 3


@cache
def typestore(distro: str = "jazzy") -> Any:
    if distro not in DISTROS:
        raise ValueError(f"ROS 2 distribution {distro!r} is not supported; choose one of {', '.join(DISTROS)}")
    return get_typestore(DISTROS[distro])


def type_hash(ros_type: str, distro: str = "jazzy") -> str:
    """``RIHS01_<sha256 hex>`` of a message type, as ROS 2 (Iron and later) computes it."""
    return typestore(distro).hash_rihs01(ros_type)


class Ros2Messages:
    """Builds and serializes the bridge's messages for one rig (``frame_id`` of the poses, ``hardware_id``)."""

    def __init__(self, rig: str, frame_id: str = "ring", distro: str = "jazzy") -> None:
        ts = typestore(distro)
        self.ts = ts
        self.rig = rig
        self.frame_id = frame_id
        t = ts.types
        self._Time, self._Header = t["builtin_interfaces/msg/Time"], t["std_msgs/msg/Header"]
        self._Pose, self._PoseStamped = t["geometry_msgs/msg/Pose"], t[POSE_TYPE]
        self._Point, self._Quat = t["geometry_msgs/msg/Point"], t["geometry_msgs/msg/Quaternion"]
        self._Array, self._Status = t[STATUS_TYPE], t["diagnostic_msgs/msg/DiagnosticStatus"]
        self._KV = t["diagnostic_msgs/msg/KeyValue"]
        self.status_name = f"stringpose/{rig}/pose"

    def header(self, t_ns: int) -> Any:
        sec, nanosec = divmod(int(t_ns), 1_000_000_000)
        return self._Header(stamp=self._Time(sec=sec, nanosec=nanosec), frame_id=self.frame_id)

    def pose_stamped(self, s: PoseSample) -> Any:
        x_mm, y_mm, z_mm = s.pos_mm
        w, qx, qy, qz = s.quat_wxyz
        pose = self._Pose(position=self._Point(x=x_mm / 1000.0, y=y_mm / 1000.0, z=z_mm / 1000.0),
                          orientation=self._Quat(x=qx, y=qy, z=qz, w=w))  # fmt: skip
        return self._PoseStamped(header=self.header(s.t_ns), pose=pose)

    def pose_cdr(self, s: PoseSample) -> bytes:
        """CDR (little-endian, with its 4-byte encapsulation header) of the sample's PoseStamped; the sample must be
        valid (an invalid pose is never published as a pose)."""
        if not s.valid:
            raise ValueError(f"sample {s.seq} is not valid: it has no PoseStamped")
        return bytes(self.ts.serialize_cdr(self.pose_stamped(s), POSE_TYPE))

    def status(self, s: PoseSample) -> Any:
        names = _names(s.flags)
        if not s.valid:
            level = ERROR
        elif s.flags & ~int(INVALIDATING_FLAGS):
            level = WARN
        else:
            level = OK
        text = ("valid" if s.valid else "INVALID") + (": " + " ".join(names) if names else "")
        kv = self._KV
        values = [kv(key="seq", value=str(s.seq)), kv(key="valid", value=str(s.valid).lower()),
                  kv(key="flags", value=str(s.flags)), kv(key="calibration", value=s.calibration),
                  kv(key="t_mono_ns", value=str(s.t_mono_ns))]  # fmt: skip
        st = self._Status(level=level, name=self.status_name, message=text, hardware_id=self.rig, values=values)
        return self._Array(header=self.header(s.t_ns), status=[st])

    def status_cdr(self, s: PoseSample) -> bytes:
        return bytes(self.ts.serialize_cdr(self.status(s), STATUS_TYPE))

    def stale_cdr(self, t_ns: int, reason: str) -> bytes:
        """A STALE status: no fresh valid sample (``reason``), stamped with this host's wall clock ``t_ns``."""
        st = self._Status(level=STALE, name=self.status_name, message=f"STALE: {reason}", hardware_id=self.rig,
                          values=[])  # fmt: skip
        return bytes(self.ts.serialize_cdr(self._Array(header=self.header(t_ns), status=[st]), STATUS_TYPE))
