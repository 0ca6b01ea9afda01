"""A ROS 2 subscription as ``rmw_zenoh_cpp`` would make it, for tests: the key it would subscribe to, and the checks
it applies to the graph and to every sample -- written from rmw_zenoh's design document and sources
(``liveliness_utils.cpp`` Entity::make / keyexpr_to_qos, ``rmw_subscription_data.cpp`` on_sample,
``attachment_helpers.cpp``), independently of ``stringpose.bridges.rmw_zenoh`` which it checks.

* Liveliness tokens under ``@ros2_lv/<domain>/``: split on ``/``; at least 9 parts, none empty; admin space
  ``@ros2_lv``; entity kind one of NN MP MS SS SC; a non-node entity has 13 parts and a QoS part that parses
  (6 ``:``-separated fields; history ``kind,depth``, deadline and lifespan ``s,ns``, liveliness ``kind,s,ns``; each
  number empty or decimal; each enum value one rmw knows). Names are demangled (``%`` -> ``/``).
* Data: the key ``<domain>/<topic w/o leading slash>/<pkg>::msg::dds_::<Name>_/<type hash>``; a sample without an
  attachment is dropped ("Unable to obtain attachment"); the attachment deserializes as int64, int64, a 16-byte
  array (zenoh-ext: 8 + 8 + length 16 + 16 = 33 bytes); the payload is CDR with its encapsulation header and
  deserializes as the topic's type (rosbags' deserializer).
"""

from __future__ import annotations

import struct
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import xxhash
from rosbags.typesys import Stores, get_typestore

from stringpose_client.session import open_session

KINDS = {"NN", "MP", "MS", "SS", "SC"}
RELIABILITY = {"0", "1", "2", "3"}  # SYSTEM_DEFAULT RELIABLE BEST_EFFORT UNKNOWN
DURABILITY = {"0", "1", "2", "3"}  # SYSTEM_DEFAULT TRANSIENT_LOCAL VOLATILE UNKNOWN
HISTORY = {"0", "1", "2", "3"}  # SYSTEM_DEFAULT KEEP_LAST KEEP_ALL UNKNOWN
LIVELINESS = {"0", "1", "3", "4", "5"}  # SYSTEM_DEFAULT AUTOMATIC (2 deprecated) MANUAL_BY_TOPIC UNKNOWN BEST_AVAILABLE


class Rejected(ValueError):
    pass


def _number(s: str) -> None:
    if s and not s.isdigit():
        raise Rejected(f"QoS number {s!r} is not decimal")


def parse_qos(part: str) -> dict[str, str]:
    f = part.split(":")
    if len(f) < 6:
        raise Rejected(f"QoS {part!r} has {len(f)} fields, needs 6")
    hist, dl, ls, lv = (x.split(",") for x in f[2:6])
    if len(hist) < 2 or len(dl) < 2 or len(ls) < 2 or len(lv) < 3:
        raise Rejected(f"QoS {part!r}: a component has too few sub-fields")
    for value, allowed in ((f[0], RELIABILITY), (f[1], DURABILITY), (hist[0], HISTORY), (lv[0], LIVELINESS)):
        if value and value not in allowed:
            raise Rejected(f"QoS {part!r}: unknown enum value {value!r}")
    for n in (hist[1], *dl[:2], *ls[:2], *lv[1:3]):
        _number(n)
    return {"reliability": f[0], "durability": f[1], "history": hist[0], "depth": hist[1]}


@dataclass
class Entity:
    key: str
    domain_id: int
    zid: str
    nid: str
    id: str
    kind: str
    enclave: str
    namespace: str
    node: str
    topic: str | None = None
    type_name: str | None = None
    type_hash: str | None = None
    qos: dict[str, str] | None = None

    @property
    def gid(self) -> bytes:
        """rmw_zenoh: XXH3-128 of the token's key expression, low64 then high64, little-endian."""
        d = xxhash.xxh3_128(self.key.encode()).digest()  # canonical form: big-endian, high64 first
        return d[8:][::-1] + d[:8][::-1]


def parse_token(key: str) -> Entity:
    parts = key.split("/")
    if len(parts) < 9:
        raise Rejected(f"token with {len(parts)}/9 parts: {key}")
    if any(not p for p in parts):
        raise Rejected(f"token with empty parts: {key}")
    if parts[0] != "@ros2_lv":
        raise Rejected(f"token with admin space {parts[0]!r}")
    if parts[5] not in KINDS:
        raise Rejected(f"token with entity kind {parts[5]!r}")
    if not parts[1].isdigit():
        raise Rejected(f"domain id {parts[1]!r}")

    def dm(s: str) -> str:
        return s.replace("%", "/")

    e = Entity(key, int(parts[1]), parts[2], parts[3], parts[4], parts[5], dm(parts[6]), dm(parts[7]), dm(parts[8]))
    if e.kind != "NN":
        if len(parts) < 13:
            raise Rejected(f"{e.kind} token without topic, type, hash and QoS: {key}")
        e.topic, e.type_name, e.type_hash = dm(parts[9]), dm(parts[10]), dm(parts[11])
        e.qos = parse_qos(parts[12])
    return e


def expected_key(domain_id: int, topic: str, ros_type: str, type_hash: str) -> str:
    pkg, sub, name = ros_type.split("/")
    return f"{domain_id}/{topic.lstrip('/')}/{pkg}::{sub}::dds_::{name}_/{type_hash}"


@dataclass
class Accepted:
    key: str
    sequence_number: int
    source_timestamp_ns: int
    gid: bytes
    message: Any
    cdr: bytes
    rx_t_ns: int = 0  # this host's wall clock when the sample arrived


@dataclass
class RmwZenohSubscription:
    """Subscribes through ``router`` to ``topic`` of ``ros_type`` as an rmw_zenoh subscription would."""

    router: str
    topic: str
    ros_type: str
    domain_id: int = 0
    distro: Stores = Stores.ROS2_JAZZY
    accepted: list[Accepted] = field(default_factory=list)
    rejected: list[str] = field(default_factory=list)
    entities: dict[str, Entity] = field(default_factory=dict)
    bad_tokens: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.ts = get_typestore(self.distro)
        self.type_hash = self.ts.hash_rihs01(self.ros_type)
        self.key = expected_key(self.domain_id, self.topic, self.ros_type, self.type_hash)
        self._lock = threading.Lock()
        self.session = open_session("client", [self.router])
        self._lv = self.session.liveliness().declare_subscriber(
            f"@ros2_lv/{self.domain_id}/**", self._on_token, history=True
        )
        self._sub = self.session.declare_subscriber(self.key, self._on_sample)

    def _on_token(self, sample: Any) -> None:
        key = str(sample.key_expr)
        with self._lock:
            if str(sample.kind).endswith("DELETE"):
                self.entities.pop(key, None)
                return
            try:
                self.entities[key] = parse_token(key)
            except Rejected as exc:
                self.bad_tokens.append(str(exc))

    def _on_sample(self, sample: Any) -> None:
        rx_t_ns = time.time_ns()
        att = sample.attachment
        with self._lock:
            if att is None:
                self.rejected.append("Unable to obtain attachment")
                return
            a = att.to_bytes()
            if len(a) != 33 or a[16] != 16:
                self.rejected.append(f"attachment of {len(a)} bytes is not int64, int64, 16-byte GID")
                return
            seq, ts_ns = struct.unpack_from("<qq", a, 0)
            cdr = sample.payload.to_bytes()
            if cdr[:4] != b"\x00\x01\x00\x00":
                self.rejected.append(f"payload header {cdr[:4].hex()} is not CDR little-endian")
                return
            try:
                msg = self.ts.deserialize_cdr(cdr, self.ros_type)
            except Exception as exc:
                self.rejected.append(f"payload does not deserialize as {self.ros_type}: {exc!r}")
                return
            self.accepted.append(Accepted(str(sample.key_expr), seq, ts_ns, a[17:], msg, cdr, rx_t_ns))

    def publishers(self) -> list[Entity]:
        with self._lock:
            return [e for e in self.entities.values() if e.kind == "MP" and e.topic == self.topic]

    def nodes(self) -> list[Entity]:
        with self._lock:
            return [e for e in self.entities.values() if e.kind == "NN"]

    def snapshot(self) -> list[Accepted]:
        with self._lock:
            return list(self.accepted)

    def close(self) -> None:
        self.session.close()
