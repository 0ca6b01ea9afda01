"""What a publisher must do on Zenoh to be an ordinary ROS 2 topic for nodes running ``rmw_zenoh_cpp``.

Checked against rmw_zenoh's design document (docs/design.md) and its sources (``liveliness_utils.cpp``,
``attachment_helpers.cpp``, ``rmw_publisher_data.cpp``, ``rmw_subscription_data.cpp``) as released for ROS 2
Jazzy (rmw_zenoh 0.2.x) and Kilted (0.6.x); docs/ros2.md says what changed between releases.

* Data key expression: ``<domain_id>/<topic without the leading slash>/<DDS type name>/<type hash>``, e.g.
  ``0/stringpose/rig1/pose/geometry_msgs::msg::dds_::PoseStamped_/RIHS01_10f3...``.
* Payload: CDR, little-endian, with the 4-byte encapsulation header (the bridge gets it from rosbags).
* Liveliness tokens (how the ROS graph learns about a node and its publishers; ``ros2 topic list`` reads them):
  ``@ros2_lv/<domain>/<zid>/<nid>/<id>/<kind>/<enclave>/<namespace>/<node>`` and, for a publisher (kind ``MP``),
  ``/<topic>/<type>/<type hash>/<qos>`` after it; every name with ``/`` mangled to ``%``; no part may be empty.
* Attachment on every sample (a subscriber drops samples without one): zenoh-ext serialization of
  ``(int64 sequence number, int64 source timestamp ns, 16-byte GID)`` -- 8 + 8 + a length byte 16 + 16 = 33 bytes.
  Sequence numbers start at 1 and grow by one per publisher.
* The GID of an entity: XXH3-128 of its liveliness key expression, low 64 bits then high 64 bits, little-endian.

Nothing here opens a session; ``bridges/ros2.py`` does.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import xxhash
import zenoh
import zenoh.ext as zext

ADMIN_SPACE = "@ros2_lv"
NODE, PUBLISHER, SUBSCRIPTION, SERVICE, CLIENT = "NN", "MP", "MS", "SS", "SC"
GID_SIZE = 16  # RMW_GID_STORAGE_SIZE since Iron (Humble had 24)
ATTACHMENT_SIZE = 8 + 8 + 1 + GID_SIZE

# rmw's QoS enum values (rmw/types.h) as they appear in a liveliness token
RELIABLE, BEST_EFFORT = 1, 2
TRANSIENT_LOCAL, VOLATILE = 1, 2
KEEP_LAST, KEEP_ALL = 1, 2

_ROS_NAME_TOKEN = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def check_ros_name(name: str, what: str = "name") -> str:
    """A fully qualified ROS name (``/a/b``): tokens of letters, digits and ``_``, none starting with a digit."""
    if not name.startswith("/") or name.endswith("/") and name != "/":
        raise ValueError(f"ROS {what} {name!r} must start with '/' and not end with one")
    for token in name.strip("/").split("/") if name != "/" else []:
        if not _ROS_NAME_TOKEN.match(token):
            raise ValueError(
                f"ROS {what} {name!r}: {token!r} is not a valid token (letters, digits, '_'; not starting with a digit)"
            )
    return name


def mangle(name: str) -> str:
    """rmw_zenoh's mangling of a name inside a liveliness token: every ``/`` becomes ``%``."""
    return name.replace("/", "%")


def demangle(part: str) -> str:
    return part.replace("%", "/")


def dds_type_name(ros_type: str) -> str:
    """``geometry_msgs/msg/PoseStamped`` -> ``geometry_msgs::msg::dds_::PoseStamped_`` (the name in the key)."""
    pkg, kind, name = ros_type.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def topic_key_expr(domain_id: int, topic: str, ros_type: str, type_hash: str) -> str:
    """The data key expression of ``topic`` (fully qualified, e.g. ``/stringpose/rig1/pose``)."""
    check_ros_name(topic, "topic")
    return f"{int(domain_id)}/{topic.strip('/')}/{dds_type_name(ros_type)}/{type_hash}"


@dataclass(frozen=True, slots=True)
class Qos:
    """The QoS a publisher advertises in its token (deadline, lifespan, liveliness left at their defaults)."""

    reliability: int = RELIABLE
    durability: int = VOLATILE
    history: int = KEEP_LAST
    depth: int = 10

    def token_part(self) -> str:
        """``<reliability>:<durability>:<history>,<depth>:<deadline s>,<ns>:<lifespan s>,<ns>:<liveliness>,<s>,<ns>``;
        an empty field is rmw_zenoh's default (deadline, lifespan and liveliness are left empty here)."""
        return f"{self.reliability}:{self.durability}:{self.history},{self.depth}:,:,:,,"


@dataclass(frozen=True, slots=True)
class NodeInfo:
    domain_id: int
    zid: str  # the Zenoh session id as zenoh prints it (str(session.info.zid()))
    node_id: int
    namespace: str  # "/stringpose"
    name: str  # "stringpose_bridge"
    enclave: str = "/"

    def __post_init__(self) -> None:
        check_ros_name(self.namespace, "namespace")
        check_ros_name(self.enclave, "enclave")
        if not _ROS_NAME_TOKEN.match(self.name):
            raise ValueError(f"ROS node name {self.name!r} must be letters, digits and '_', not starting with a digit")
        if not self.zid or "/" in self.zid:
            raise ValueError(f"zenoh id {self.zid!r} is not a session id")


def _entity_prefix(node: NodeInfo, entity_id: int, kind: str) -> str:
    parts = [ADMIN_SPACE, str(node.domain_id), node.zid, str(node.node_id), str(entity_id), kind,
             mangle(node.enclave), mangle(node.namespace), mangle(node.name)]  # fmt: skip
    return "/".join(parts)


def node_token(node: NodeInfo) -> str:
    """The node's liveliness key expression (its entity id is its node id, as in rmw_zenoh)."""
    return _entity_prefix(node, node.node_id, NODE)


def publisher_token(node: NodeInfo, entity_id: int, topic: str, ros_type: str, type_hash: str, qos: Qos) -> str:
    """A publisher's liveliness key expression (kind ``MP``)."""
    check_ros_name(topic, "topic")
    tail = [mangle(topic), mangle(dds_type_name(ros_type)), mangle(type_hash), qos.token_part()]
    return "/".join([_entity_prefix(node, entity_id, PUBLISHER), *tail])


def entity_gid(token: str) -> bytes:
    """The 16-byte GID rmw_zenoh derives from an entity's liveliness key expression."""
    h = xxhash.xxh3_128_intdigest(token.encode())  # (high64 << 64) | low64
    return (h & (2**64 - 1)).to_bytes(8, "little") + (h >> 64).to_bytes(8, "little")


def encode_attachment(sequence_number: int, source_timestamp_ns: int, gid: bytes) -> bytes:
    """The 33-byte attachment of one sample, with zenoh's own serializer (zenoh-ext, what rmw_zenoh uses)."""
    if len(gid) != GID_SIZE:
        raise ValueError(f"a GID has {GID_SIZE} bytes, got {len(gid)}")
    if sequence_number < 1:
        raise ValueError("rmw_zenoh sequence numbers start at 1")
    data = zext.z_serialize((zext.Int64(sequence_number), zext.Int64(source_timestamp_ns), bytes(gid)))
    return data.to_bytes()


def decode_attachment(data: bytes) -> tuple[int, int, bytes]:
    """(sequence number, source timestamp ns, GID) of an attachment; ValueError unless it is well-formed."""
    if len(data) != ATTACHMENT_SIZE:
        raise ValueError(f"an rmw_zenoh attachment has {ATTACHMENT_SIZE} bytes, got {len(data)}")
    try:
        seq, ts, gid = zext.z_deserialize(tuple[zext.Int64, zext.Int64, bytes], zenoh.ZBytes(data))
    except zext.ZDeserializeError as exc:
        raise ValueError(f"attachment does not deserialize: {exc}") from None
    if len(gid) != GID_SIZE:
        raise ValueError(f"attachment GID has {len(gid)} bytes, not {GID_SIZE}")
    return int(seq), int(ts), bytes(gid)
