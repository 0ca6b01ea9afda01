"""``stringpose ros2`` as a process between a core (a test publisher of pose samples) and a Zenoh router standing in
for ``rmw_zenohd``; a subscription in the test applies rmw_zenoh's own acceptance rules
(tests/support/rmw_zenoh_subscriber.py): graph tokens, key and type hash, attachment, CDR payload."""

from __future__ import annotations

import sys
import time

import pytest

from stringpose_client.messages import ENCODING, Flags, Keys, encode_pose_fields
from stringpose_client.session import open_session
from tests.support.processes import REPO, free_tcp_port, spawn, stringpose_cmd, wait_until
from tests.support.rmw_zenoh_subscriber import RmwZenohSubscription

pytestmark = pytest.mark.integration
RIG = "rostest"
POSE_TOPIC = f"/stringpose/{RIG}/pose"
STATUS_TOPIC = f"/stringpose/{RIG}/pose_status"


class FakeCore:
    """Publishes pose samples like the core (peer listening on ``endpoint``, liveliness token ``alive``)."""

    def __init__(self, endpoint: str) -> None:
        self.session = open_session("peer", [], [endpoint])
        self.keys = Keys(RIG)
        self.pub = self.session.declare_publisher(self.keys.pose, encoding=ENCODING)
        self.token = self.session.liveliness().declare_token(self.keys.alive)
        self.seq = 0
        self.sent: dict[int, tuple[bool, int, int, list[float]]] = {}
        self.payloads: dict[int, bytes] = {}

    def send(self, valid: bool = True, flags: int = 0) -> int:
        self.seq += 1
        seq = self.seq
        t_ns = time.time_ns()
        pos = [10.0 + seq * 0.001, -2.5, 150.0]
        self.payloads[seq] = payload = encode_pose_fields(
            seq, t_ns, time.monotonic_ns(), self.seq * 49152, pos, [0.9998, 0.02, 0.0, 0.0],
            [0.0, 0.0, 0.04], [400.0] * 6, 1e-4, 3, valid, flags, "paper-table2",
        )  # fmt: skip
        self.pub.put(payload)
        self.sent.setdefault(seq, (valid, flags, t_ns, pos))
        return seq

    def resend(self, payload: bytes) -> None:
        self.pub.put(payload)

    def close(self) -> None:
        self.session.close()


@pytest.fixture
def rig(tmp_path):
    router_ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    core_ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    router_cmd = [sys.executable, str(REPO / "tests/support/zenoh_router.py"), str(REPO / "docker/zenohd.json5"),
                  router_ep]  # fmt: skip
    with spawn(router_cmd, tmp_path, "router") as router:
        wait_until(lambda: "ROUTER READY" in router.log(), 30, "the router", router)
        core = FakeCore(core_ep)
        try:
            cmd = stringpose_cmd("ros2", "--rig", RIG, "--zenoh-connect", core_ep, "--router", router_ep,
                                 "--stale-after-ms", "200")  # fmt: skip
            with spawn(cmd, tmp_path, "bridge") as bridge:
                wait_until(lambda: "ROS2 BRIDGE READY" in bridge.log(), 60, "the bridge", bridge)
                pose = RmwZenohSubscription(router_ep, POSE_TOPIC, "geometry_msgs/msg/PoseStamped")
                status = RmwZenohSubscription(router_ep, STATUS_TOPIC, "diagnostic_msgs/msg/DiagnosticArray")
                try:
                    # until the subscriptions have propagated: valid samples until one comes through
                    wait_until(lambda: (core.send(), len(pose.snapshot()) > 0)[1], 30, "a first pose", bridge)
                    yield core, pose, status, bridge
                finally:
                    pose.close()
                    status.close()
        finally:
            core.close()


def test_poses_and_status_reach_an_rmw_zenoh_subscription(rig):
    core, pose, status, bridge = rig
    wait_until(lambda: len(pose.publishers()) == 1 and len(status.publishers()) == 1, 10, "the MP tokens", bridge)
    first = core.seq + 1
    plan = [(True, 0), (False, int(Flags.NOT_HOMED)), (True, int(Flags.UNCALIBRATED)),
            (False, int(Flags.BOARD_TIMEOUT)), (True, 0)] * 10  # fmt: skip
    for valid, flags in plan:
        core.send(valid, flags)
        time.sleep(0.002)
    last = core.seq
    stamp = {v[2]: s for s, v in core.sent.items()}

    def seqs_of(msgs):
        return [stamp[m.message.header.stamp.sec * 1_000_000_000 + m.message.header.stamp.nanosec] for m in msgs]

    def sample_statuses():  # leave out STALE ones (the bridge may report one before the first sample): own stamp
        return [a for a in status.snapshot() if a.message.status[0].level != 3]

    wait_until(lambda: max(seqs_of(pose.snapshot())) == last, 10, "the last pose", bridge)
    wait_until(lambda: len([s for s in seqs_of(sample_statuses()) if s >= first]) == len(plan), 10, "all statuses")

    # rmw_zenoh's rules held for every sample (a rejected one would be listed) and for every token
    assert pose.rejected == [] and status.rejected == []
    assert pose.bad_tokens == [] and status.bad_tokens == []
    # the graph: one node /stringpose/rostest_bridge, publishers on both topics with the expected type and hash
    (node,) = pose.nodes()
    assert (node.namespace, node.node, node.enclave, node.kind) == ("/stringpose", f"{RIG}_bridge", "/", "NN")
    (mp,) = pose.publishers()
    assert mp.type_name == "geometry_msgs::msg::dds_::PoseStamped_"
    assert mp.type_hash == pose.type_hash == "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8"
    assert mp.zid == node.zid and mp.nid == node.nid and mp.qos["reliability"] == "1"
    assert pose.key == "0/stringpose/rostest/pose/geometry_msgs::msg::dds_::PoseStamped_/" + pose.type_hash

    got = [a for a in pose.snapshot() if seqs_of([a])[0] >= first]
    # valid samples only, each once, in order; metres, the sample's own wall clock, frame ring
    assert seqs_of(got) == [s for s in range(first, last + 1) if core.sent[s][0]]
    for a in got:
        valid, flags, t_ns, pos_mm = core.sent[seqs_of([a])[0]]
        m = a.message
        assert m.header.frame_id == "ring"
        assert m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec == t_ns
        assert [m.pose.position.x, m.pose.position.y, m.pose.position.z] == pytest.approx([p / 1000 for p in pos_mm])
        assert (m.pose.orientation.w, m.pose.orientation.x) == pytest.approx((0.9998, 0.02))
        assert a.gid == mp.gid  # the attachment's GID is the one rmw_zenoh derives from the publisher's token
    all_pose = pose.snapshot()
    assert [a.sequence_number for a in all_pose] == list(
        range(all_pose[0].sequence_number, all_pose[0].sequence_number + len(all_pose))
    )  # the publisher's own sequence numbers: one more per sample, no gap

    levels = {seqs_of([a])[0]: a.message.status[0] for a in sample_statuses()}
    for s in range(first, last + 1):
        valid, flags, _, _ = core.sent[s]
        st = levels[s]
        assert st.level == (0 if valid and not flags else 1 if valid else 2)
        assert ("valid" if valid else "INVALID") in st.message
        assert {kv.key: kv.value for kv in st.values}["flags"] == str(flags)


def test_a_sample_without_the_attachment_is_dropped_by_the_subscription(rig):
    """The acceptance rule is live: the same key without an attachment is what current rmw_zenoh drops."""
    core, pose, status, bridge = rig
    s = open_session("client", [pose.router])
    try:
        pub = s.declare_publisher(pose.key)
        time.sleep(0.5)
        wait_until(lambda: (pub.put(pose.snapshot()[-1].cdr), len(pose.rejected) > 0)[1], 10, "a rejection")
    finally:
        s.close()
    assert pose.rejected[0] == "Unable to obtain attachment"
    (mp,) = pose.publishers()
    assert all(a.gid == mp.gid for a in pose.snapshot())  # what was accepted is the bridge's, with its attachment


def test_the_core_going_away_is_a_stale_status(rig):
    core, pose, status, bridge = rig
    core.close()  # its liveliness token goes with it
    wait_until(lambda: any(a.message.status[0].level == 3 for a in status.snapshot()), 15, "a STALE status", bridge)
    st = next(a.message.status[0] for a in status.snapshot() if a.message.status[0].level == 3)
    assert st.message.startswith("STALE")


def test_a_sample_older_than_one_forwarded_is_never_republished(rig):
    """A duplicate or late sample from the core (delivered again, after newer ones) does not become a ROS pose
    again: ROS sees the pose stream only move forward."""
    core, pose, status, bridge = rig
    for _ in range(5):
        core.send()
        time.sleep(0.002)
    newest = core.seq
    wait_until(lambda: core.sent[newest][2] in stamps(pose), 10, "the newest pose", bridge)
    n_before = len(pose.snapshot())
    core.resend(core.payloads[newest - 3])  # an old sample, again
    core.resend(core.payloads[newest])  # the newest, again
    core.send()  # then a fresh one
    wait_until(lambda: core.sent[core.seq][2] in stamps(pose), 10, "the fresh pose after the duplicates", bridge)
    st = stamps(pose)
    assert len(pose.snapshot()) == n_before + 1  # only the fresh one
    assert len(st) == len(set(st)) and st == sorted(st)  # each once, never backwards in time


def stamps(sub) -> list[int]:
    return [a.message.header.stamp.sec * 1_000_000_000 + a.message.header.stamp.nanosec for a in sub.snapshot()]
