"""A subscriber process for the recovery test: PoseSubscriber (live + recovered callbacks) and a Recorder on one
session; on SIGTERM it waits for pending recoveries, closes both and writes what it saw as JSON.

    python -m tests.support.recovery_child --rig R --endpoint EP --out OUT.json --record OUT.sprec [--config-file F]

JSON: live (seqs given to on_sample, in call order), recovered (seqs given to on_recovered, in call order),
latest_backwards (times the polled latest() seq went down), lost (Lost events), stats, recorder (its stats).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import threading
from dataclasses import asdict
from pathlib import Path

from stringpose_client.recorder import Recorder
from stringpose_client.subscriber import PoseSubscriber


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rig", required=True)
    ap.add_argument("--endpoint", required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--record", type=Path, required=True)
    ap.add_argument("--config-file")
    args = ap.parse_args()
    live: list[int] = []
    recovered: list[int] = []
    lost: list[dict] = []
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    sub = PoseSubscriber(args.rig, [args.endpoint], config_file=args.config_file, stale_after_ms=50,
                         on_sample=lambda s: live.append(s.seq), on_recovered=lambda s: recovered.append(s.seq),
                         on_lost=lambda ev: lost.append(asdict(ev)), open_timeout_s=30)  # fmt: skip
    rec = Recorder(args.record, args.rig, session=sub.session)
    backwards = 0
    polls = 0
    last = -1
    print("ready", flush=True)
    while not stop.wait(0.001):  # the "latest" path, as a robot controller polls it: never back in seq
        s = sub.latest()
        if s is not None:
            polls += 1
            if s.seq < last:
                backwards += 1
            last = s.seq
    sub.wait_recovered(10.0)
    rec_stats = rec.close()
    stats = sub.stats
    sub.close()
    args.out.write_text(json.dumps({"live": live, "recovered": recovered, "lost": lost, "stats": stats,
                                    "latest_backwards": backwards, "latest_polls": polls, "recorder": rec_stats}))
    os._exit(0)


if __name__ == "__main__":
    main()
