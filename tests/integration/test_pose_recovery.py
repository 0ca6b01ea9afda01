"""Samples lost on the way are recovered from the core's pose history: every published seq arrives exactly once.

Real processes: ``stringpose emulator``, ``stringpose core`` and a subscriber process (tests/support/
recovery_child.py: a PoseSubscriber with on_recovered plus a Recorder on the same session). To force real loss,
both ends of the link get small TCP buffers (16 kB, through ``zenoh.config_file``) and the subscriber process is
stopped with SIGSTOP for 1.5 s: the core's transmit queue overflows and Zenoh drops samples there (the core
publishes with congestion control DROP). After SIGCONT the subscriber must have every seq the core published in
the window exactly once -- live (on_sample) or recovered (on_recovered), never both -- with some of them actually
recovered (the loss was real), none lost, the live path strictly increasing in seq, the polled latest() never
going back; and the recording must hold the same seqs once each (S or R frames). A plain Zenoh subscriber (no
recovery, as a user's own script) beside it still receives samples.
"""

from __future__ import annotations

import json
import signal
import time

import msgpack
import pytest
import yaml

from stringpose.config import PUBLISHED_CALIBRATION_FILE
from stringpose_client.messages import Keys, encode_map
from stringpose_client.recorder import Recording
from stringpose_client.session import open_session_retrying
from tests.support.processes import PYTHON, free_tcp_port, free_udp_port, spawn, stringpose_cmd, wait_until

pytestmark = pytest.mark.integration

RIG = "recovery"
KEYS = Keys(RIG)
STALL_S = 1.5


def counters(session) -> dict:
    for r in session.get(KEYS.cmd_counters, payload=encode_map({}), timeout=5.0):
        if r.ok is not None:
            return msgpack.unpackb(r.ok.payload.to_bytes())
    raise AssertionError("the core did not answer cmd/counters")


def test_lost_samples_are_recovered_exactly_once_and_never_fresh(tmp_path):
    udp = free_udp_port()
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    (tmp_path / "core-zenoh.json5").write_text('{ transport: { link: { tcp: { so_sndbuf: 16384 } } } }')
    (tmp_path / "sub-zenoh.json5").write_text('{ transport: { link: { tcp: { so_rcvbuf: 16384 } } } }')
    cfg = tmp_path / "core.yaml"
    cfg.write_text(yaml.safe_dump({"zenoh": {"config_file": str(tmp_path / "core-zenoh.json5")}}))
    out, rec_path = tmp_path / "child.json", tmp_path / "rec.sprec"
    with (
        spawn(stringpose_cmd("core", "--config", str(cfg), "--rig", RIG, "--board-port", str(udp),
                             "--zenoh-listen", ep, "--calibration", str(PUBLISHED_CALIBRATION_FILE),
                             "--calibration-id", "table2"), tmp_path, "core") as core,
        spawn(stringpose_cmd("emulator", "--port", str(udp), "--rig", RIG, "--zenoh-connect", ep, "--motion",
                             "walk"), tmp_path, "emulator"),
        spawn([PYTHON, "-m", "tests.support.recovery_child", "--rig", RIG, "--endpoint", ep, "--out", str(out),
               "--record", str(rec_path), "--config-file", str(tmp_path / "sub-zenoh.json5")],
              tmp_path, "child") as child,
    ):  # fmt: skip
        session = open_session_retrying("client", [ep], [], None, 30)
        try:
            plain: list[int] = []  # a plain zenoh subscriber, as a user's own script: no recovery, still served
            plain_sub = session.declare_subscriber(KEYS.pose, lambda s: plain.append(1))
            wait_until(lambda: "ready" in child.log(), 60, "the subscriber process", child)
            wait_until(lambda: counters(session)["counters"]["samples"] > 2000, 60, "the core publishing", core)
            time.sleep(1.0)  # the subscriber is receiving
            c0 = counters(session)
            child.signal(signal.SIGSTOP)
            time.sleep(STALL_S)
            child.signal(signal.SIGCONT)
            time.sleep(3.0)  # backlog, gap detection, history query
            c1 = counters(session)
            child.stop(timeout_s=30)
            plain_sub.undeclare()
        finally:
            session.close()
    r = json.loads(out.read_text())
    q0, q1 = int(c0["seq"]), int(c1["seq"])
    published = int(c1["counters"]["samples"] - c0["counters"]["samples"])
    live = [q for q in r["live"] if q0 < q <= q1]
    recovered = [q for q in r["recovered"] if q0 < q <= q1]
    st = r["stats"]
    assert recovered, f"no sample was lost and recovered: the stall did not overflow the transport ({st})"
    assert len(set(live)) == len(live) and len(set(recovered)) == len(recovered), "a seq was delivered twice"
    assert not set(live) & set(recovered), "a seq was delivered both live and recovered"
    assert len(live) + len(recovered) == published, (
        f"published {published} in seq {q0 + 1}..{q1}, got {len(live)} live + {len(recovered)} recovered; "
        f"lost events {r['lost'][:5]}, stats {st}"
    )
    assert st["lost"] == 0 and not r["lost"]
    assert all(b > a for a, b in zip(r["live"], r["live"][1:], strict=False)), "the live path went back in seq"
    assert r["latest_backwards"] == 0 and r["latest_polls"] > 0
    assert st["out_of_order"] == 0
    assert plain, "a plain zenoh subscriber got no sample"
    # the recording: the same seqs, once each, the recovered ones as R frames
    rec = Recording(rec_path)
    got = [(s.sample.seq, s.recovered) for s in rec if q0 < s.sample.seq <= q1]
    seqs = [q for q, _ in got]
    assert len(seqs) == len(set(seqs)) == published
    assert sorted(q for q, rcv in got if rcv) == sorted(recovered)
    assert rec.trailer["lost"] == 0 and rec.trailer["recovered"] >= len(recovered)
