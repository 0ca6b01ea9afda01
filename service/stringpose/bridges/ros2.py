"""The ROS 2 bridge: the core's pose on Zenoh -> ROS 2 topics that ``rmw_zenoh_cpp`` nodes subscribe to.

    core --(stringpose/<rig>/pose, msgpack)--> bridge --(rmw_zenoh keys, CDR, attachment)--> rmw_zenohd --> ROS 2

It runs as its own process (``stringpose ros2``) with two Zenoh client sessions: one to the core (or the stringpose
router) for the pose, one to the ROS deployment's ``rmw_zenohd`` router -- rmw_zenoh's router does not broker
between peers, so a publisher outside ROS has to be its client (one session when both endpoints are the same).

Topics (domain ``domain_id``, node ``/stringpose/<rig>_bridge``):

* ``/stringpose/<rig>/pose`` -- ``geometry_msgs/msg/PoseStamped``, valid samples only;
* ``/stringpose/<rig>/pose_status`` -- ``diagnostic_msgs/msg/DiagnosticArray``, one per sample (valid or not), and
  a STALE one when no valid sample has come for ``stale_after_ms`` or the core's liveliness token went away.

Samples reach ROS in the order the core published them and never older than one already forwarded
(``PoseSubscriber``'s ordering rule); their stamp is the core's own wall clock, so a late pose shows its age.
What rmw_zenoh requires and where it is checked: ``rmw_zenoh.py``.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Sequence
from typing import Any

import zenoh

from stringpose_client.messages import PoseSample
from stringpose_client.session import open_session_retrying
from stringpose_client.subscriber import PoseSubscriber
from stringpose_client.watchdog import StaleEvent

from ..interop.ros2_messages import POSE_TYPE, STATUS_TYPE, Ros2Messages, type_hash
from . import rmw_zenoh as rz


class Ros2Publisher:
    """One rmw_zenoh publisher: its data key, its liveliness token, its GID and its own sequence numbers."""

    def __init__(self, session: Any, node: rz.NodeInfo, entity_id: int, topic: str, ros_type: str, hash_: str,
                 qos: rz.Qos) -> None:  # fmt: skip
        self.topic = topic
        self.key_expr = rz.topic_key_expr(node.domain_id, topic, ros_type, hash_)
        self.token_key = rz.publisher_token(node, entity_id, topic, ros_type, hash_, qos)
        self.gid = rz.entity_gid(self.token_key)
        self.sequence_number = 0
        self._lock = threading.Lock()
        self._pub = session.declare_publisher(
            self.key_expr, congestion_control=zenoh.CongestionControl.DROP, reliability=zenoh.Reliability.RELIABLE
        )
        self._token = session.liveliness().declare_token(self.token_key)

    def put(self, cdr: bytes) -> None:
        with self._lock:  # Zenoh's receive thread and the watchdog thread both publish status
            self.sequence_number += 1
            att = rz.encode_attachment(self.sequence_number, time.time_ns(), self.gid)
            self._pub.put(cdr, attachment=att)

    def close(self) -> None:
        for d in (self._token, self._pub):
            with contextlib.suppress(Exception):  # the session may already be closed
                d.undeclare()


class Ros2Bridge:
    """Subscribes to ``rig``'s poses and republishes them for rmw_zenoh (see the module docstring)."""

    def __init__(
        self,
        rig: str,
        core_connect: Sequence[str],
        router_connect: Sequence[str],
        *,
        domain_id: int = 0,
        distro: str = "jazzy",
        frame_id: str = "ring",
        stale_after_ms: float = 100.0,
        open_timeout_s: float = 10.0,
        qos: rz.Qos | None = None,
    ) -> None:
        if not 0 <= domain_id <= 232:
            raise ValueError(f"ROS_DOMAIN_ID must be 0..232, got {domain_id}")
        self.rig = rig
        self.messages = Ros2Messages(rig, frame_id, distro)
        self.stats = {"received": 0, "poses": 0, "statuses": 0, "invalid": 0, "stale": 0, "errors": 0}
        self.last_error = ""
        namespace = "/stringpose"
        rz.check_ros_name(f"{namespace}/{rig}", "topic prefix (from the rig id)")
        self.pose_topic = f"{namespace}/{rig}/pose"
        self.status_topic = f"{namespace}/{rig}/pose_status"
        self._sessions: list[Any] = []
        self._publishers: list[Ros2Publisher] = []
        self._node_token: Any = None
        self._sub: PoseSubscriber | None = None
        try:
            self.ros_session = open_session_retrying("client", router_connect, (), None, open_timeout_s)
            self._sessions.append(self.ros_session)
            if list(core_connect) == list(router_connect):
                self.core_session = self.ros_session
            else:
                self.core_session = open_session_retrying("client", core_connect, (), None, open_timeout_s)
                self._sessions.append(self.core_session)
            self.node = rz.NodeInfo(domain_id, str(self.ros_session.info.zid()), 0, namespace, f"{rig}_bridge")
            self.node_token_key = rz.node_token(self.node)
            self._node_token = self.ros_session.liveliness().declare_token(self.node_token_key)
            q = qos or rz.Qos()
            self.pose_pub = Ros2Publisher(self.ros_session, self.node, 1, self.pose_topic, POSE_TYPE,
                                          type_hash(POSE_TYPE, distro), q)  # fmt: skip
            self.status_pub = Ros2Publisher(self.ros_session, self.node, 2, self.status_topic, STATUS_TYPE,
                                            type_hash(STATUS_TYPE, distro), q)  # fmt: skip
            self._publishers += [self.pose_pub, self.status_pub]
            self._sub = PoseSubscriber(rig, session=self.core_session, on_sample=self._on_sample,
                                       stale_after_ms=stale_after_ms, on_stale=self._on_stale)  # fmt: skip
        except Exception:
            self.close()
            raise

    def _on_sample(self, s: PoseSample) -> None:  # Zenoh's receive thread
        st = self.stats
        st["received"] += 1
        try:
            if s.valid:
                self.pose_pub.put(self.messages.pose_cdr(s))
                st["poses"] += 1
            else:
                st["invalid"] += 1
            self.status_pub.put(self.messages.status_cdr(s))
            st["statuses"] += 1
        except Exception as exc:  # counted and kept: a bad sample must not stop the bridge
            st["errors"] += 1
            self.last_error = repr(exc)

    def _on_stale(self, ev: StaleEvent) -> None:  # the watchdog thread
        self.stats["stale"] += 1
        try:
            age = "" if ev.age_ms is None else f" (last valid sample {ev.age_ms:.0f} ms ago)"
            if ev.reason != "closed":
                self.status_pub.put(self.messages.stale_cdr(time.time_ns(), f"{ev.reason}{age}"))
        except Exception as exc:
            self.stats["errors"] += 1
            self.last_error = repr(exc)

    def subscriber_stats(self) -> dict[str, int]:
        return self._sub.stats if self._sub is not None else {}

    def close(self) -> None:
        if self._sub is not None:
            self._sub.close()
            self._sub = None
        for p in self._publishers:
            p.close()
        self._publishers = []
        if self._node_token is not None:
            with contextlib.suppress(Exception):
                self._node_token.undeclare()
            self._node_token = None
        for s in self._sessions:
            with contextlib.suppress(Exception):
                s.close()
        self._sessions = []

    def __enter__(self) -> Ros2Bridge:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
