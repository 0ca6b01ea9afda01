"""Soak: emulator + core + API + a subscriber at 1 kHz for ``--duration`` seconds (default 600); nothing lost?

    .venv/bin/python bench/soak.py [--duration 600] [--rate-hz 1000] [--rss-interval 5]

Not part of CI's normal run (10 minutes). Processes (real, on free loopback ports): ``stringpose emulator`` (walking
subject, true geometry paper Table 2), ``stringpose core`` (that geometry as calibration, homed with the emulator's
true offsets), ``stringpose api`` (polled for /api/v1/status every 2 s, as a monitor would) and a subscriber process
(``PoseSubscriber``) that records the seq of every sample it receives. Beside them, for the whole run, a reference
pacer process (a bare thread that sleeps, then spins to each 1 ms deadline, doing no work): this machine's
pacing limit under the same load, the baseline of the lateness figures.

Figures (measured over the run after a warm-up of ``--warmup`` s):

* published: samples the core published in the window (its own ``samples`` counter, from ``cmd/counters`` at the
  window's ends); received: those of them (by seq) the subscriber got live; gaps = published - received (lost on
  the way, before recovery); recovered: those of the gaps the subscriber fetched from the core's pose history
  (``on_recovered``); lost = published - received - recovered (after recovery; the subscriber's own count of
  unrecoverable samples is ``lost_reported``); missed_ticks: ticks the core itself skipped (overruns, flagged
  LATE on the next sample; not samples);
* rss_growth_mb: per process, RSS (psutil) at the end minus after the warm-up (medians of three readings); the
  JSON's figure is the largest over the processes; rss_growth_ratio: that over the process's own RSS then;
* lateness: the core's whole-run tick lateness (its --stats-file) p50/p99/max beside the reference pacer's, and
  over time (the p99 of each status window, summarized per minute);
* valid_fraction and the API's status polls (errors).

The LAST line of stdout is one JSON object with at least: duration_s, published, received, gaps, recovered,
lost, rss_growth_mb, lateness_p99_us (plus ratios against the baselines).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
PY = sys.executable
RIG = "soak"
TOKEN = "soak-token-0123456789abcdef0123"


# ---------------------------------------------------------------------------------------------- roles
def role_subscriber(endpoint: str, out: Path, max_seq: int) -> None:
    """PoseSubscriber: marks every received seq in a bitmap; at SIGTERM writes the bitmap and its stats."""
    import numpy as np

    from stringpose_client.subscriber import PoseSubscriber

    seen = np.zeros(max_seq, dtype=np.uint8)  # 1: received live, 2: recovered
    counts = {"received": 0, "valid": 0, "dup": 0, "out_of_order": 0, "beyond": 0, "recovered": 0}
    last = [-1]
    lost_at: list[tuple[float, int]] = []  # (monotonic s, missing) of gaps the core did not flag as skipped ticks

    def cb(s) -> None:
        counts["received"] += 1
        if last[0] >= 0 and s.seq > last[0] + 1 and not s.flags & 64 and len(lost_at) < 100_000:  # 64: LATE
            lost_at.append((time.monotonic(), s.seq - last[0] - 1))
        if s.valid:
            counts["valid"] += 1
        q = s.seq
        if q < last[0]:
            counts["out_of_order"] += 1
        last[0] = max(last[0], q)
        if q >= max_seq:
            counts["beyond"] += 1
        elif seen[q]:
            counts["dup"] += 1
        else:
            seen[q] = 1

    def on_recovered(s) -> None:  # recovery thread: late samples, never fresh
        counts["recovered"] += 1
        q = s.seq
        if q >= max_seq:
            counts["beyond"] += 1
        elif seen[q]:
            counts["dup"] += 1
        else:
            seen[q] = 2

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    sub = PoseSubscriber(RIG, [endpoint], on_sample=cb, on_recovered=on_recovered, stale_after_ms=50,
                         open_timeout_s=30)  # fmt: skip
    print("subscriber ready", flush=True)
    stop.wait()
    sub.wait_recovered(10.0)
    st = sub.stats
    sub.close()
    np.save(out.with_suffix(".npy"), seen)
    out.write_text(json.dumps({**counts, "stats": st, "lost_at": lost_at}))
    os._exit(0)


def role_reference(rate_hz: float, duration_s: float, out: Path) -> None:
    """A bare thread: sleep until ~200 us before each deadline, then spin; absolute schedule, skips overruns."""
    import numpy as np

    period = 1.0 / rate_hz
    spin = min(200e-6, period * 0.4)
    lat = np.zeros(int(duration_s * rate_hz) + 10)
    n = 0
    missed = 0
    t0 = time.perf_counter() + 0.01
    k = 0
    end = t0 + duration_s
    while True:
        due = t0 + k * period
        if due > end or n >= lat.size:
            break
        now = time.perf_counter()
        if due - now > spin:
            time.sleep(due - now - spin)
        while time.perf_counter() < due:
            pass
        now = time.perf_counter()
        lat[n] = now - due
        n += 1
        k_next = int((now - t0) / period) + 1
        missed += k_next - k - 1
        k = k_next
    a = lat[:n] * 1e6
    out.write_text(json.dumps({"ticks": n, "missed": missed, "lateness_p50_us": float(np.percentile(a, 50)),
                               "lateness_p99_us": float(np.percentile(a, 99)), "lateness_max_us": float(a.max())}))


# ---------------------------------------------------------------------------------------------- the run
class Procs:
    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, args: list[str], env: dict | None = None) -> subprocess.Popen:
        log = open(self.tmp / f"{name}.log", "wb")  # noqa: SIM115 - closed when the process ends
        p = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, cwd=REPO, start_new_session=True,
                             env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})})
        self.procs[name] = p
        return p

    def stop(self, name: str, timeout_s: float = 15.0) -> int | None:
        from stringpose.procutil import stop_process

        return stop_process(self.procs[name], timeout_s)

    def stop_all(self) -> None:
        for name in reversed(list(self.procs)):
            self.stop(name)

    def log(self, name: str) -> str:
        f = self.tmp / f"{name}.log"
        return f.read_text(errors="replace")[-3000:] if f.exists() else ""


def wait_for(pred, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with contextlib.suppress(Exception):
            if pred():
                return
        time.sleep(0.1)
    raise RuntimeError(f"timed out after {timeout_s} s waiting for {what}")


def query(session, key: str, payload: dict | None = None, timeout_s: float = 5.0) -> dict:
    import msgpack

    from stringpose_client.messages import encode_map

    for r in session.get(key, payload=encode_map(payload or {}), timeout=timeout_s):
        if r.ok is not None:
            return msgpack.unpackb(r.ok.payload.to_bytes())
    raise RuntimeError(f"no reply from {key}")


def open_retrying(connect: list[str], timeout_s: float = 30.0):
    """A Zenoh client session, retried while its peer is not listening yet."""
    from stringpose_client.session import open_session

    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return open_session("client", connect)
        except Exception:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def median3(xs: list[float]) -> float:
    s = sorted(xs[:3])
    return s[len(s) // 2]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--role", choices=("subscriber", "reference"))
    ap.add_argument("--endpoint")
    ap.add_argument("--out", type=Path)
    ap.add_argument("--max-seq", type=int, default=0)
    ap.add_argument("--duration", type=float, default=600.0, help="measured seconds (after the warm-up)")
    ap.add_argument("--warmup", type=float, default=20.0)
    ap.add_argument("--rate-hz", type=float, default=1000.0)
    ap.add_argument("--rss-interval", type=float, default=5.0)
    args = ap.parse_args()
    if args.role == "subscriber":
        role_subscriber(args.endpoint, args.out, args.max_seq)
        return 0
    if args.role == "reference":
        role_reference(args.rate_hz, args.duration, args.out)
        return 0

    import httpx
    import numpy as np
    import psutil
    import yaml
    from tests.support.processes import free_tcp_port, free_udp_port

    from stringpose_client.messages import Keys, decode_status

    keys = Keys(RIG)
    tmp = Path(tempfile.mkdtemp(prefix="stringpose-soak-"))
    udp, http = free_udp_port(), free_tcp_port()
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    emu_ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    cfg = tmp / "rig.yaml"
    cfg.write_text(yaml.safe_dump({
        "rig": {"id": RIG}, "board": {"port": udp}, "zenoh": {"listen": [ep]},
        "core": {"calibration_store": str(tmp / "store")},
        "emulator": {"port": udp, "motion": "walk", "seed": 9},
        "api": {"port": http, "state_dir": str(tmp / "api-state"), "zenoh_connect": [ep]},
    }))  # fmt: skip
    total_s = args.warmup + args.duration
    procs = Procs(tmp)
    session = None
    print(f"soak: {args.duration:.0f} s (+{args.warmup:.0f} s warm-up) at {args.rate_hz:g} Hz; logs in {tmp}",
          flush=True)
    try:
        procs.start("emulator", [PY, "-m", "stringpose.cli", "emulator", "--config", str(cfg), "--zenoh-connect",
                                 ep, "--zenoh-listen", emu_ep])  # fmt: skip
        session = open_retrying([emu_ep])
        wait_for(lambda: query(session, f"{keys.emulator_cmd}/state", timeout_s=1.0), 30, "the emulator")
        offsets = query(session, f"{keys.emulator_cmd}/state")["true_homing_offsets_counts"]
        stats_file = tmp / "core-stats.json"
        procs.start("core", [PY, "-m", "stringpose.cli", "core", "--config", str(cfg), "--rate-hz", str(args.rate_hz),
                             "--calibration", str(REPO / "config/geometry-published-calibration.yaml"),
                             "--calibration-id", "table2", "--homing-offsets", ",".join(map(str, offsets)),
                             "--stats-file", str(stats_file)])  # fmt: skip
        session.close()
        session = open_retrying([ep])
        statuses: list = []
        st_sub = session.declare_subscriber(keys.status, lambda s: statuses.append(
            (time.monotonic(), decode_status(s.payload.to_bytes()))))  # fmt: skip
        wait_for(lambda: statuses and statuses[-1][1].board_link == "ok", 60, "the core reading the board")
        procs.start("api", [PY, "-m", "stringpose.cli", "api", "--config", str(cfg), "--log-level", "warning"],
                    env={"STRINGPOSE_API_TOKEN": TOKEN})
        url = f"http://127.0.0.1:{http}"
        wait_for(lambda: httpx.get(url + "/healthz", timeout=1.0).status_code == 200, 60, "the API")
        max_seq = int((total_s + 120) * args.rate_hz * 1.05) + 100_000
        sub_out = tmp / "subscriber.json"
        procs.start("subscriber", [PY, __file__, "--role", "subscriber", "--endpoint", ep, "--out", str(sub_out),
                                   "--max-seq", str(max_seq)])  # fmt: skip
        ref_out = tmp / "reference.json"
        procs.start("reference", [PY, __file__, "--role", "reference", "--rate-hz", str(args.rate_hz),
                                  "--duration", str(total_s), "--out", str(ref_out)])  # fmt: skip
        pids = {n: procs.procs[n].pid for n in ("emulator", "core", "api", "subscriber")}
        ps = {n: psutil.Process(p) for n, p in pids.items()}
        rss: dict[str, list[tuple[float, float]]] = {n: [] for n in ps}
        api_polls = {"ok": 0, "errors": 0}
        stop_poll = threading.Event()

        def poll_api() -> None:
            with httpx.Client(base_url=url, timeout=5.0) as c:
                while not stop_poll.wait(2.0):
                    try:
                        ok = c.get("/api/v1/status").status_code == 200
                    except httpx.HTTPError:
                        ok = False
                    api_polls["ok" if ok else "errors"] += 1

        poller = threading.Thread(target=poll_api, daemon=True)
        poller.start()
        time.sleep(args.warmup)
        c0 = query(session, keys.cmd_counters)
        t_w0 = time.monotonic()
        next_rss = t_w0
        next_note = t_w0 + 60
        while time.monotonic() - t_w0 < args.duration:
            now = time.monotonic()
            if now >= next_rss:
                for n, p in ps.items():
                    with contextlib.suppress(psutil.Error):
                        rss[n].append((now - t_w0, p.memory_info().rss / 2**20))
                next_rss += args.rss_interval
            if now >= next_note:
                last = statuses[-1][1] if statuses else None
                print(f"  {now - t_w0:5.0f} s: core seq {last.seq if last else '?'}, rate {last.rate_hz:.0f} Hz, "
                      f"valid {last.valid_fraction:.3f}, rss "
                      + ", ".join(f"{n} {v[-1][1]:.0f} MB" for n, v in rss.items() if v), flush=True)
                next_note += 60
            for n, p in procs.procs.items():
                if n != "reference" and p.poll() is not None:
                    raise RuntimeError(f"{n} exited with {p.returncode}:\n{procs.log(n)}")
            time.sleep(0.2)
        c1 = query(session, keys.cmd_counters)
        t_w1 = time.monotonic()
        stop_poll.set()
        time.sleep(0.5)  # the last samples of the window reach the subscriber
        procs.stop("subscriber")
        st_sub.undeclare()
        procs.stop("api")
        procs.stop("core")
        procs.stop("emulator")
        procs.procs["reference"].wait(total_s + 60)
        sub = json.loads(sub_out.read_text())
        seen = np.load(sub_out.with_suffix(".npy"))
        core_stats = json.loads(stats_file.read_text())
        ref = json.loads(ref_out.read_text())
    finally:
        if session is not None:
            with contextlib.suppress(Exception):
                session.close()
        procs.stop_all()

    q0, q1 = int(c0["seq"]), int(c1["seq"])
    published = int(c1["counters"]["samples"] - c0["counters"]["samples"])
    missed = int(c1["loop"]["missed_ticks"] - c0["loop"]["missed_ticks"])
    window_codes = seen[q0 + 1 : q1 + 1]
    window = window_codes > 0
    received = int((window_codes == 1).sum())
    recovered = int((window_codes == 2).sum())
    # gap events: runs of missing seqs in the window (a core-skipped tick is one too; see missed_ticks)
    miss = ~window
    gap_events = int(np.sum(miss[1:] & ~miss[:-1]) + (1 if miss.size and miss[0] else 0))
    valid = int(c1["counters"]["valid"] - c0["counters"]["valid"])
    growth = {}
    for n, series in rss.items():
        vals = [v for _, v in series]
        if len(vals) >= 6:
            start, end = median3(vals[:3]), median3(vals[-3:])
            growth[n] = {"start_mb": round(start, 1), "end_mb": round(end, 1), "growth_mb": round(end - start, 2),
                         "max_mb": round(max(vals), 1)}
    worst = max(growth.items(), key=lambda kv: kv[1]["growth_mb"]) if growth else (None, {"growth_mb": None})
    in_window = [s for t, s in statuses if t_w0 <= t <= t_w1]
    per_min: list[float] = []
    for m in range(int(np.ceil(args.duration / 60))):
        w = [s.lateness_p99_us for t, s in statuses if t_w0 + 60 * m <= t < t_w0 + 60 * (m + 1)]
        if w:
            per_min.append(round(float(np.median(w)), 1))
    lat = core_stats["lateness"]
    # when samples went missing without the core saying it skipped those ticks (no LATE on the next sample)
    lost_per_min = [0] * max(1, int(np.ceil(args.duration / 60)))
    for t, k in sub.get("lost_at", []):
        m = int((t - t_w0) // 60)
        if 0 <= m < len(lost_per_min):
            lost_per_min[m] += k
    result = {
        "duration_s": round(t_w1 - t_w0, 1),
        "rate_hz_target": args.rate_hz,
        "published": published,
        "received": received,
        "gaps": published - received,
        "recovered": recovered,
        "lost": published - received - recovered,
        "lost_reported": sub["stats"].get("lost"),
        "skipped_reported": sub["stats"].get("skipped"),
        "received_ratio": received / published if published else None,
        "delivered_ratio": (received + recovered) / published if published else None,
        "seq_gap_events": gap_events,
        "missed_ticks": missed,
        "duplicates": sub["dup"],
        "out_of_order": sub["out_of_order"],
        "valid_fraction": valid / published if published else None,
        "rss_growth_mb": worst[1]["growth_mb"],
        "rss_growth_process": worst[0],
        "rss_growth_ratio": (worst[1]["growth_mb"] / worst[1]["start_mb"]) if worst[0] else None,
        "rss": growth,
        "lateness_p50_us": lat["p50_us"],
        "lateness_p99_us": lat["p99_us"],
        "lateness_max_us": lat["max_us"],
        "reference_lateness_p99_us": ref["lateness_p99_us"],
        "lateness_p99_ratio_vs_reference": lat["p99_us"] / ref["lateness_p99_us"] if ref["lateness_p99_us"] else None,
        "lateness_p99_per_minute_us": per_min,
        "unflagged_missing_per_minute": lost_per_min,
        "status_messages": len(in_window),
        "board_timeouts": int(c1["counters"]["board_timeouts"] - c0["counters"]["board_timeouts"]),
        "api_polls": api_polls,
        "rate_hz": core_stats["rate_hz"],
        "logs": str(tmp),
    }
    print(f"published {published}, received {received} (gaps {published - received}), recovered {recovered}, "
          f"lost {published - received - recovered}; core skipped {missed} ticks; "
          f"valid {result['valid_fraction']:.4f}; RSS growth {result['rss_growth_mb']} MB ({worst[0]}); lateness "
          f"p99 {lat['p99_us']:.0f} us vs reference {ref['lateness_p99_us']:.0f} us")
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
