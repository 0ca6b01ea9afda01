"""Nothing given to stringpose is lost or half-written.

Calibration store -- a kill at ANY point of a write. A child process performs a sequence of store writes (seed
the paper calibrations, add a calibration with its dataset, activate it) with every file-system step the store
makes traced: temp-file creation, the data write (split in two so a kill can land in the middle of it), fsync,
link / replace, unlink, the directory fsync. A dry run counts the steps; then, for every step k, a child is
SIGKILLed right there (before the step, and half-way through each data write) and the store is checked:
it opens (removing stray temp files), lists only complete, checksummed calibrations (no problem reported), the
active pointer names a calibration that exists (the old one or the new one, never anything else), every stored
dataset is the content its name hashes, and the core's reader (``load_active_geometry``) works.
tests/unit/test_calibration_store.py already kills between writing a temp file and renaming it; this walks
every step of whole writes.

Recorder -- a slow disk. The recorder's writer thread is slowed the way a real disk stalls (a write that blocks
for 300 ms every few hundred samples, an fsync that takes 250 ms): fed at 1 kHz with the default queue, it must
write every sample it received, in order, with none dropped; with a queue too small for the stall, the drops are
counted in its stats, in the file (D frames and trailer), and the rest is intact. A full disk (ENOSPC) is
counted and reported, never silent. The same with the recorder subscribed to a real core over Zenoh.

Uploaded datasets with malformed content (JSON and CSV): NaN, infinities, wrong shapes, too few poses, wrong
types, a huge body, broken encodings -> a 4xx that says what is wrong, and nothing stored.
"""

from __future__ import annotations

import errno
import hashlib
import json
import math
import os
import subprocess
import sys
import textwrap
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from stringpose.calibration.store import DESIGNED_ID, TMP_PREFIX, CalibrationStore, load_active_geometry
from stringpose_client.messages import encode_pose_fields
from stringpose_client.recorder import Recorder, Recording
from tests.support.processes import REPO

pytestmark = pytest.mark.integration

# ---------------------------------------------------------------------------------------------- the store
WRITER = textwrap.dedent(
    r"""
    import os, signal, sys, json
    import stringpose.calibration.store as st
    from stringpose.config import published_calibration

    root, mode, kill_at = sys.argv[1], sys.argv[2], int(sys.argv[3])
    steps = []

    def step(name):
        steps.append(name)
        if mode == "kill" and len(steps) == kill_at:
            os.kill(os.getpid(), signal.SIGKILL)  # dies right here: no cleanup, no finally

    real_os, real_tempfile = st.os, st.tempfile

    class Half:  # a file whose writes are done in two halves, with a step in between
        def __init__(self, f):
            self.f = f
        def write(self, data):
            step("write")
            h = len(data) // 2
            self.f.write(data[:h]); self.f.flush()
            step("write-half")
            n = self.f.write(data[h:])
            return n
        def __getattr__(self, name):
            return getattr(self.f, name)
        def __enter__(self):
            return self
        def __exit__(self, *a):
            return self.f.__exit__(*a)

    class Os:
        def __getattr__(self, name):
            return getattr(real_os, name)
        def fdopen(self, fd, *a, **k):
            return Half(real_os.fdopen(fd, *a, **k))
        def fsync(self, fd):
            step("fsync"); real_os.fsync(fd)
        def link(self, a, b):
            step("link"); real_os.link(a, b)
        def replace(self, a, b):
            step("replace"); real_os.replace(a, b)
        def unlink(self, p):
            step("unlink"); real_os.unlink(p)

    class Tempfile:
        def __getattr__(self, name):
            return getattr(real_tempfile, name)
        def mkstemp(self, *a, **k):
            step("mkstemp")
            return real_tempfile.mkstemp(*a, **k)

    st.os, st.tempfile = Os(), Tempfile()
    store = st.CalibrationStore.open(root, "rig1")
    st.seed_paper_calibrations(store)
    g = published_calibration()
    g2 = type(g)(g.base_mm, g.helmet_mm, g.dl_mm + 0.25, name="x")
    ds = {"raw_lengths_mm": [[40.0 + k] * 6 for k in range(30)], "poses": [[0.0] * 6 for _ in range(30)]}
    store.add(g2, {"rms_mm": 0.01}, dataset_hash=st.dataset_sha256(ds), source="dataset", dataset=ds,
              cal_id="new-cal")
    store.set_active("new-cal")
    store.set_active(st.PAPER_TABLE2_ID)
    print(json.dumps(steps))
    """
)


def _run_writer(root: Path, mode: str, k: int = 0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", WRITER, str(root), mode, str(k)], cwd=REPO, capture_output=True,
                          text=True, timeout=60)  # fmt: skip


def _check_store(root: Path, k: int, steps: list[str]) -> str | None:
    """The invariants after a kill at step k; None when they hold, else what is wrong."""
    where = f"killed at step {k} ({steps[k - 1]!r}, after {steps[max(0, k - 4):k - 1]})"
    store = CalibrationStore.open(root, "rig1")
    if list(root.rglob(TMP_PREFIX + "*")):
        return f"{where}: stray temp files after open: {list(root.rglob(TMP_PREFIX + '*'))}"
    records, problems = store.list()
    if problems:
        return f"{where}: unreadable records {problems}"
    ids = {r.id for r in records}
    if not ids <= {DESIGNED_ID, "paper-table2", "new-cal"}:
        return f"{where}: unexpected records {ids}"
    active = store.active_id() if store.active_path.exists() else None
    if active is not None and active not in ids:
        return f"{where}: the active pointer names {active!r}, which is not a stored calibration ({ids})"
    if active is not None:
        cal_id, _ = load_active_geometry(root, "rig1")
        if cal_id != active:
            return f"{where}: the core's reader sees {cal_id!r}, the pointer {active!r}"
    for p in store.datasets_dir.glob("*.json"):
        if hashlib.sha256(p.read_bytes()).hexdigest() != p.stem:
            return f"{where}: dataset {p.name} does not hold what its name hashes (a half-written file)"
    stored = {p.stem for p in store.datasets_dir.iterdir()}
    if "new-cal" in ids and store.get("new-cal").dataset_sha256 not in stored:
        return f"{where}: calibration new-cal is stored but its dataset is not"
    return None


def test_the_store_survives_a_kill_at_every_step_of_a_write(tmp_path):
    dry = _run_writer(tmp_path / "dry", "trace")
    assert dry.returncode == 0, dry.stderr[-3000:]
    steps = json.loads(dry.stdout.strip().splitlines()[-1])
    assert {"mkstemp", "write", "write-half", "fsync", "link", "replace", "unlink"} <= set(steps), steps
    assert len(steps) >= 30, steps

    def one(k: int) -> str | None:
        root = tmp_path / f"k{k:03d}"
        r = _run_writer(root, "kill", k)
        if r.returncode != -9:
            return f"step {k}: the child was not killed there (rc {r.returncode}): {r.stderr[-500:]}"
        return _check_store(root, k, steps)

    with ThreadPoolExecutor(max_workers=max(2, min(4, os.cpu_count() or 2))) as ex:
        failures = [f for f in ex.map(one, range(1, len(steps) + 1)) if f]
    assert not failures, "\n".join(failures)
    # and the writes complete when nobody kills them: every invariant, with the final state
    assert _check_store(tmp_path / "dry", len(steps), steps) is None
    assert CalibrationStore.open(tmp_path / "dry", "rig1").active_id() == "paper-table2"


# ---------------------------------------------------------------------------------------------- the recorder
def payload(seq: int) -> bytes:
    return encode_pose_fields(seq, 1_700_000_000_000_000_000 + seq * 1_000_000, seq * 1_000_000, seq * 49152,
                              [0.1, 0.2, 0.3], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [40.0] * 6, 0.0, 1, True, 0,
                              "cal")  # fmt: skip


class StallingDisk(Recorder):
    """A disk that stalls: every ``every`` samples a write blocks ``stall_s``; every flush with fsync is slow."""

    def __init__(self, *a, every: int = 400, stall_s: float = 0.3, fsync_s: float = 0.25, **k) -> None:
        self.every, self.stall_s, self.fsync_s = every, stall_s, fsync_s
        self.n = 0
        self.stalls = 0
        super().__init__(*a, **k)
        w = self._writer
        real_flush = w.flush

        def slow_flush(fsync: bool = False) -> None:
            if fsync:
                time.sleep(self.fsync_s)
            real_flush(fsync)

        w.flush = slow_flush

    def _write_sample(self, item) -> None:
        self.n += 1
        if self.n % self.every == 0:
            self.stalls += 1
            time.sleep(self.stall_s)
        super()._write_sample(item)


def _feed_at_1khz(rec: Recorder, n: int) -> int:
    accepted = 0
    t0 = time.monotonic()
    for s in range(n):
        accepted += rec.feed(payload(s))
        due = t0 + (s + 1) / 1000.0
        while time.monotonic() < due:
            time.sleep(max(0.0, due - time.monotonic() - 0.0002))
    return accepted


def test_a_stalling_disk_loses_nothing_with_the_default_queue(tmp_path):
    path = tmp_path / "stall.sprec"
    rec = StallingDisk(path, subscribe=False, flush_interval_s=0.05, fsync_interval_s=0.1)
    accepted = _feed_at_1khz(rec, 2500)
    st = rec.close()
    assert rec.stalls >= 5, "the disk did not stall: the test would prove nothing"
    assert st["dropped"] == 0 and st["write_errors"] == 0
    assert accepted == st["received"] == st["written"] == 2500
    r = Recording(path)
    assert [g.sample.seq for g in r] == list(range(2500))
    assert r.trailer["dropped"] == 0 and r.summary()["missed_upstream"] == 0


def test_a_queue_too_small_for_the_stall_drops_and_says_so(tmp_path):
    path = tmp_path / "small.sprec"
    rec = StallingDisk(path, subscribe=False, queue_size=100, flush_interval_s=0.05, fsync_interval_s=0.1)
    accepted = _feed_at_1khz(rec, 2000)
    st = rec.close()
    assert st["dropped"] > 0 and st["dropped"] + st["written"] == st["received"] == 2000
    assert accepted == st["written"]
    r = Recording(path)
    seqs = [g.sample.seq for g in r]
    assert len(seqs) == st["written"] and seqs == sorted(seqs)
    assert r.trailer["dropped"] == st["dropped"] and r.drops and r.drops[-1]["dropped"] <= st["dropped"]
    assert r.summary()["dropped_by_recorder"] == st["dropped"]


def test_a_full_disk_is_counted_and_reported(tmp_path):
    class FullDisk(Recorder):
        def _write_sample(self, item) -> None:
            if item[2] and self.stats["written"] >= 100:
                raise OSError(errno.ENOSPC, "No space left on device")
            super()._write_sample(item)

    rec = FullDisk(tmp_path / "full.sprec", subscribe=False, flush_interval_s=0.05)
    for s in range(300):
        rec.feed(payload(s))
    st = rec.close()
    assert st["written"] == 100 and st["write_errors"] == 200 and "No space left" in (st["error"] or "")
    r = Recording(tmp_path / "full.sprec")
    assert len(list(r)) == 100 and r.trailer["write_errors"] == 200
    assert r.summary()["write_errors"] == 200  # the reader's summary says so too, not only the live stats


def test_the_recorder_on_a_real_core_loses_nothing_on_a_stalling_disk(tmp_path):
    from stringpose.config import PUBLISHED_CALIBRATION_FILE
    from tests.support.processes import free_tcp_port, free_udp_port, spawn, stringpose_cmd, wait_until

    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    with spawn(stringpose_cmd("core", "--rig", "rec", "--board-port", str(free_udp_port()), "--zenoh-listen", ep,
                              "--calibration", str(PUBLISHED_CALIBRATION_FILE)), tmp_path, "core") as core:  # fmt: skip
        path = tmp_path / "live.sprec"
        rec = StallingDisk(path, "rec", [ep], every=300, stall_s=0.3, open_timeout_s=30)
        try:
            wait_until(lambda: rec.stats["received"] > 3000, 60, "3 s of samples", core)
        finally:
            st = rec.close()
    assert rec.stalls >= 5
    assert st["dropped"] == 0 and st["write_errors"] == 0 and st["written"] == st["received"]
    r = Recording(path)
    s = r.summary()
    assert s["samples"] == st["written"] and s["dropped_by_recorder"] == 0
    seqs = [g.sample.seq for g in r]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)


# ---------------------------------------------------------------------------------------------- uploads
def _good_dataset(n: int = 40) -> dict:
    from stringpose.config import published_calibration
    from stringpose.rig.model import RigModel

    rng = np.random.default_rng(4)
    poses = np.zeros((n, 6))
    poses[:, :3] = rng.uniform(-8, 8, (n, 3))
    poses[:, 3:] = np.radians(rng.uniform(-5, 5, (n, 3)))
    rig = RigModel(published_calibration(), noise_mm=0.002, seed=1)
    return {"raw_lengths_mm": rig.measured_raw_lengths_mm(poses).tolist(), "poses": poses.tolist()}


def _csv(ds: dict) -> str:
    from stringpose.api.datasets import csv_from_dataset

    return csv_from_dataset(ds["raw_lengths_mm"], ds["poses"])


def _bad_uploads() -> list[tuple[str, str, bytes]]:
    good = _good_dataset()
    n = len(good["poses"])

    def js(d) -> bytes:
        return json.dumps(d, allow_nan=True).encode()

    def with_(key, value) -> dict:
        return {**good, key: value}

    nan_rows = [list(r) for r in good["raw_lengths_mm"]]
    nan_rows[3][2] = math.nan
    inf_rows = [list(r) for r in good["poses"]]
    inf_rows[5][0] = math.inf
    csv_good = _csv(good)
    lines = csv_good.splitlines()
    return [
        ("json NaN length", "application/json", js(with_("raw_lengths_mm", nan_rows))),
        ("json inf pose", "application/json", js(with_("poses", inf_rows))),
        ("json 5 lengths per row", "application/json",
         js(with_("raw_lengths_mm", [r[:5] for r in good["raw_lengths_mm"]]))),
        ("json 7 pose values", "application/json", js(with_("poses", [[*p, 0.0] for p in good["poses"]]))),
        ("json rows mismatch", "application/json", js(with_("poses", good["poses"][:-3]))),
        ("json too few poses", "application/json", js({"raw_lengths_mm": good["raw_lengths_mm"][:4],
                                                       "poses": good["poses"][:4]})),
        ("json strings", "application/json", js(with_("poses", [["a"] * 6] * n))),
        ("json nested deep", "application/json", b"[" * 5000 + b"]" * 5000),
        ("json not a map", "application/json", b"[1, 2, 3]"),
        ("json broken", "application/json", b'{"raw_lengths_mm": [[1, 2'),
        ("json not utf-8", "application/json", b'{"poses": "\xff\xfe"}'),
        ("json empty", "application/json", b""),
        ("json negative lengths", "application/json", js(with_("raw_lengths_mm", [[-5.0] * 6] * n))),
        ("csv NaN", "text/csv", "\n".join([lines[0], lines[1].replace(lines[1].split(",")[0], "nan", 1), *lines[2:]])
         .encode()),
        ("csv short row", "text/csv", "\n".join([lines[0], ",".join(lines[1].split(",")[:-2]), *lines[2:]]).encode()),
        ("csv text cell", "text/csv", "\n".join([lines[0], "x" + lines[1], *lines[2:]]).encode()),
        ("csv header only", "text/csv", (lines[0] + "\n").encode()),
        ("csv too few poses", "text/csv", "\n".join(lines[:4]).encode()),
        ("csv binary", "text/csv", bytes(range(256)) * 10),
        ("huge", "application/json", b'{"poses": [' + b"[0,0,0,0,0,0]," * 500_000 + b"[0,0,0,0,0,0]]}"),
    ]


@pytest.fixture(scope="module")
def upload_client(tmp_path_factory):
    from fastapi.testclient import TestClient

    from stringpose.api.app import create_app
    from stringpose.api.auth import Token
    from stringpose.config import Settings
    from tests.support.fake_rig import FakeLink, FakeRig, LinkEmulatorPositioner

    root = tmp_path_factory.mktemp("uploads")
    link = FakeLink(FakeRig())
    app = create_app(Settings(), token=Token("upload-token-0123456789abcdef", "t"), link=link,
                     positioner=LinkEmulatorPositioner(link, poll_s=0.0), store_root=root / "store",
                     state_dir=root / "state")  # fmt: skip
    with TestClient(app) as c:
        c.root = root
        yield c


UPLOADS = _bad_uploads()


@pytest.mark.parametrize(("name", "ctype", "body"), UPLOADS, ids=[u[0] for u in UPLOADS])
def test_a_malformed_upload_is_a_clear_4xx_and_stores_nothing(upload_client, name, ctype, body):
    c = upload_client
    root = c.root

    def files() -> dict[str, bytes]:
        return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}

    before, jobs_before = files(), len(c.get("/api/v1/jobs").json()["jobs"])
    r = c.post("/api/v1/calibrations/upload", content=body,
               headers={"Authorization": "Bearer upload-token-0123456789abcdef", "Content-Type": ctype})
    if r.status_code == 202:  # accepted for solving: the job must then fail, and store nothing
        job = r.json()["id"]
        deadline = time.monotonic() + 30
        while (j := c.get(f"/api/v1/jobs/{job}").json())["state"] not in ("failed", "succeeded", "cancelled"):
            assert time.monotonic() < deadline
            time.sleep(0.05)
        assert j["state"] == "failed", f"{name}: a malformed dataset was solved: {j}"
        assert j["error"]
    else:
        assert 400 <= r.status_code < 500, (name, r.status_code, r.text[:300])
        msg = r.json().get("error", "")
        assert msg and len(msg) < 2000, (name, r.text[:300])
    assert files() == before, f"{name}: something was stored"
    if r.status_code != 202:
        assert len(c.get("/api/v1/jobs").json()["jobs"]) == jobs_before


def test_the_well_formed_upload_is_accepted(upload_client):
    """So that the refusals above are about the content (the same dataset, intact, is solved and stored)."""
    c = upload_client
    r = c.post("/api/v1/calibrations/upload", content=_csv(_good_dataset()),
               headers={"Authorization": "Bearer upload-token-0123456789abcdef", "Content-Type": "text/csv"})
    assert r.status_code == 202, r.text
    job = r.json()["id"]
    deadline = time.monotonic() + 60
    while (j := c.get(f"/api/v1/jobs/{job}").json())["state"] not in ("failed", "succeeded", "cancelled"):
        assert time.monotonic() < deadline
        time.sleep(0.05)
    assert j["state"] == "succeeded", j



@pytest.mark.parametrize("path", ["/api/v1/calibrations", "/api/v1/homing", "/api/v1/evaluations",
                                  "/api/v1/calibrations/upload"])  # fmt: skip
def test_absurdly_nested_json_is_a_4xx_everywhere(upload_client, path):
    """Regression: 5000 nested arrays in an upload raised RecursionError out of the JSON parser (a 500)."""
    c = upload_client
    root = c.root
    before = sorted((str(p), p.stat().st_size) for p in root.rglob("*") if p.is_file())
    for body in (b"[" * 100_000 + b"]" * 100_000, b'{"a":' * 5000 + b"1" + b"}" * 5000):
        r = c.post(path, content=body, headers={"Authorization": "Bearer upload-token-0123456789abcdef",
                                                "Content-Type": "application/json"})  # fmt: skip
        assert 400 <= r.status_code < 500, (path, r.status_code, r.text[:200])
    assert sorted((str(p), p.stat().st_size) for p in root.rglob("*") if p.is_file()) == before
