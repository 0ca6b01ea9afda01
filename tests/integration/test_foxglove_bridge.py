"""``stringpose foxglove`` as a process, answered by a WebSocket client in the test speaking the Foxglove WebSocket
protocol (``foxglove.sdk.v1``): serverInfo and advertise, subscribe, binary message data; the PoseInFrame is
decoded with protobuf from the schema the server advertised."""

from __future__ import annotations

import base64
import json
import struct
import time

import pytest
from websockets.sync.client import connect

from stringpose_client.messages import ENCODING, Flags, Keys, Status, encode_pose_fields, encode_status
from stringpose_client.session import open_session
from tests.support.foxglove_decode import ProtobufDecoder
from tests.support.processes import free_tcp_port, spawn, stringpose_cmd, wait_until

pytestmark = pytest.mark.integration
RIG = "foxtest"
# the protocol the SDK serves: foxglove.sdk.v1 (the successor of foxglove.websocket.v1; same ops and binary frames)
SUBPROTOCOL = "foxglove.sdk.v1"


class FakeCore:
    def __init__(self, endpoint: str) -> None:
        self.session = open_session("peer", [], [endpoint])
        self.keys = Keys(RIG)
        self.pub = self.session.declare_publisher(self.keys.pose, encoding=ENCODING)
        self.status_pub = self.session.declare_publisher(self.keys.status, encoding=ENCODING)
        self.token = self.session.liveliness().declare_token(self.keys.alive)
        self.seq = 0
        self.sent: dict[int, tuple[int, list[float], bool]] = {}

    def send(self, valid: bool = True, flags: int = 0) -> None:
        self.seq += 1
        t_ns = time.time_ns()
        pos = [3.0, -4.0 + self.seq * 0.001, 150.0]
        quat = [0.999, 0.0, 0.0447, 0.0]
        payload = encode_pose_fields(self.seq, t_ns, time.monotonic_ns(), 0, pos, quat, [0.0, 0.0894, 0.0],
                                     [400.0] * 6, 1e-4, 3, valid, flags, "designed")  # fmt: skip
        self.pub.put(payload)
        self.sent[t_ns] = (self.seq, pos, valid)

    def send_status(self) -> None:
        st = Status(time.time_ns(), self.seq, 1000.0, 1000.0, 60.0, 150.0, 300.0, 0, 0, 0, 0, 0, 1.0, True, False,
                    "designed", "ok")  # fmt: skip
        self.status_pub.put(encode_status(st))

    def close(self) -> None:
        self.session.close()


def test_a_websocket_client_subscribes_and_decodes_a_pose(tmp_path):
    core_ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    port = free_tcp_port()
    core = FakeCore(core_ep)
    try:
        cmd = stringpose_cmd("foxglove", "--rig", RIG, "--zenoh-connect", core_ep, "--port", str(port))
        with spawn(cmd, tmp_path, "foxglove") as proc:
            wait_until(lambda: "FOXGLOVE READY" in proc.log(), 60, "the Foxglove server", proc)
            with connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL], open_timeout=10) as ws:
                channels = {}
                deadline = time.monotonic() + 10
                while len(channels) < 5 and time.monotonic() < deadline:
                    m = json.loads(ws.recv(timeout=5))
                    if m["op"] == "advertise":
                        channels.update({c["topic"]: c for c in m["channels"]})
                p = f"/stringpose/{RIG}"
                assert set(channels) >= {f"{p}/pose", f"{p}/tf", f"{p}/scene", f"{p}/sample", f"{p}/status"}
                pose_ch = channels[f"{p}/pose"]
                assert (pose_ch["encoding"], pose_ch["schemaName"]) == ("protobuf", "foxglove.PoseInFrame")
                subs = {1: f"{p}/pose", 2: f"{p}/sample", 3: f"{p}/scene", 4: f"{p}/status"}
                ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                    {"id": i, "channelId": channels[t]["id"]} for i, t in subs.items()]}))  # fmt: skip
                pb = ProtobufDecoder()
                got: dict[str, list] = {t: [] for t in subs.values()}
                deadline = time.monotonic() + 20
                while time.monotonic() < deadline and not all(got.values()):
                    core.send(valid=core.seq % 7 != 3, flags=0 if core.seq % 7 != 3 else int(Flags.LENGTH_JUMP))
                    if core.seq % 20 == 0:
                        core.send_status()
                    try:
                        frame = ws.recv(timeout=0.01)
                    except TimeoutError:
                        continue
                    if isinstance(frame, str):
                        continue
                    assert frame[0] == 0x01  # message data
                    sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
                    got[subs[sub_id]].append((log_time, frame[13:]))
                assert all(got.values()), {t: len(v) for t, v in got.items()}
    finally:
        core.close()

    schema = base64.b64decode(pose_ch["schema"])
    for log_time, data in got[f"{p}/pose"]:
        msg = pb.decode("foxglove.PoseInFrame", schema, data)
        seq, pos, valid = core.sent[log_time]  # log time = the sample's own wall clock
        assert valid  # never a pose from an invalid sample
        assert msg.frame_id == "ring"
        assert msg.timestamp.seconds * 10**9 + msg.timestamp.nanos == log_time
        assert [msg.pose.position.x, msg.pose.position.y, msg.pose.position.z] == pytest.approx(
            [v / 1000 for v in pos])  # fmt: skip
        assert msg.pose.orientation.y == pytest.approx(0.0447)
    samples = [json.loads(d) for _, d in got[f"{p}/sample"]]
    assert all(("stale" in s) or (s["valid"] is (s["flags"] == 0)) for s in samples)
    scene_schema = base64.b64decode(channels[f"{p}/scene"]["schema"])
    ids = {e.id for _, d in got[f"{p}/scene"] for e in pb.decode("foxglove.SceneUpdate", scene_schema, d).entities}
    assert "ring" in ids or "strings" in ids
    status = json.loads(got[f"{p}/status"][0][1])
    assert status["rate_hz"] == 1000.0 and status["board_link"] == "ok"
