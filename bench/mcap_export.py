"""MCAP export of a 10-minute, 1 kHz recording: rate and peak memory.

Synthesizes a recording of ``--samples`` (600 000 = 10 min at 1 kHz) pose samples with the recorder's own writer
(``RecordingWriter``), one in ten invalid, then runs in fresh child processes:

* baseline: read the recording through ``Recording`` (what any consumer of the file must do);
* export:   ``export.mcap.write`` of the same file (all channels, zstd).

Figures: peak RSS of each child (``ru_maxrss``) and the export's samples per second; as ratios, export RSS / baseline
RSS and export time / baseline read time. The target is export RSS <= 200 MB for 600 000 samples.
Prints a few lines, then ONE JSON object as the last line of stdout.
Usage: .venv/bin/python bench/mcap_export.py [--samples 600000] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CHILD = r"""
import json, resource, sys, time
from pathlib import Path
mode, src, out = sys.argv[1], Path(sys.argv[2]), Path(sys.argv[3])
t0 = time.perf_counter()
if mode == "read":
    from stringpose_client.recording import Recording
    n = sum(1 for _ in Recording(src))
    rep = {"samples": n}
else:
    from stringpose.export.mcap import McapOptions, write
    rep = write(src, out, McapOptions(overwrite=True)).as_dict()
el = time.perf_counter() - t0
print(json.dumps({"elapsed_s": el, "maxrss_kb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
                  "samples": rep["samples"], "out_bytes": rep.get("out_bytes"), "messages": rep.get("messages")}))
"""


def synthesize(path: Path, n: int) -> None:
    sys.path[:0] = [str(REPO / "clients")]
    from stringpose_client.messages import Flags, Keys, encode_pose_fields
    from stringpose_client.recording_format import RecordingWriter, header_map

    w = RecordingWriter(path, header_map("rig1", Keys("rig1").pose, 65536, {"synthetic": True}))
    t0 = 1_765_000_000_000_000_000
    for seq in range(1, n + 1):
        valid = seq % 10 != 0
        t = t0 + seq * 1_000_000
        a = 0.02 * math.sin(seq / 700)
        payload = encode_pose_fields(
            seq, t, seq * 1_000_000, seq * 49152, [10 * math.sin(seq / 900), 4 * math.cos(seq / 800), 150.0],
            [math.cos(a / 2), 0.0, math.sin(a / 2), 0.0], [0.0, a, 0.0],
            [400.0 + math.sin(seq / 300 + k) for k in range(6)], 1e-4, 3, valid,
            0 if valid else int(Flags.BOARD_TIMEOUT), "paper-table2",
        )  # fmt: skip
        w.write_sample(t + 400_000, seq * 1_000_000 + 400_000, payload)
    w.close()


def child(mode: str, src: Path, out: Path) -> dict:
    env_path = f"{REPO / 'service'}:{REPO / 'clients'}"
    r = subprocess.run([sys.executable, "-c", CHILD, mode, str(src), str(out)], capture_output=True, text=True,
                       env={"PYTHONPATH": env_path, "PATH": "/usr/bin:/bin"}, check=True)  # fmt: skip
    return json.loads(r.stdout.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=600_000)
    ap.add_argument("--keep", type=Path, help="write the files here instead of a temporary directory")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        d = args.keep or Path(tmp)
        d.mkdir(parents=True, exist_ok=True)
        src, out = d / "bench.sprec", d / "bench.mcap"
        src.unlink(missing_ok=True)
        t = time.perf_counter()
        synthesize(src, args.samples)
        print(
            f"synthesized {args.samples} samples in {time.perf_counter() - t:.1f} s: {src.stat().st_size / 1e6:.1f} MB"
        )
        base = child("read", src, out)
        print(f"baseline (read the recording): {base['elapsed_s']:.1f} s, peak RSS {base['maxrss_kb'] / 1024:.0f} MiB")
        exp = child("export", src, out)
        print(f"export: {exp['elapsed_s']:.1f} s = {exp['samples'] / exp['elapsed_s']:.0f} samples/s, peak RSS "
              f"{exp['maxrss_kb'] / 1024:.0f} MiB, {exp['out_bytes'] / 1e6:.1f} MB of MCAP")  # fmt: skip
        result = {
            "samples": args.samples,
            "recording_mb": src.stat().st_size / 1e6,
            "mcap_mb": exp["out_bytes"] / 1e6,
            "export_s": exp["elapsed_s"],
            "export_samples_per_s": exp["samples"] / exp["elapsed_s"],
            "export_speed_vs_realtime": (exp["samples"] / 1000.0) / exp["elapsed_s"],
            "export_peak_rss_mb": exp["maxrss_kb"] * 1024 / 1e6,
            "read_peak_rss_mb": base["maxrss_kb"] * 1024 / 1e6,
            "rss_ratio_export_vs_read": exp["maxrss_kb"] / base["maxrss_kb"],
            "time_ratio_export_vs_read": exp["elapsed_s"] / base["elapsed_s"],
            "target_rss_mb": 200,
            "meets_target": exp["maxrss_kb"] * 1024 / 1e6 <= 200,
        }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
