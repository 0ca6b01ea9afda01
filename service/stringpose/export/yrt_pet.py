"""``--to yrt-pet``: yrt-pet's CSV motion file, one motion frame a line.

``start_ms, r00, r01, r02, t0_mm, r10, r11, r12, t1_mm, r20, r21, r22, t2_mm, error`` -- no header line. start_ms:
the frame's start on the list-mode clock (the scanner's, via the sync mapping; a frame holds until the next line)
as a **whole, non-negative number of ms**: yrt-pet reads it into an unsigned 32-bit integer (checked against
yrt-pet's ``LORMotion::readFromFile``, docs/reconstruction.md), and a line whose start is not one -- "2500.000",
"-3" -- is not read as meant (the fraction is taken for the first matrix value and the line dropped as too long).
Starts are rounded to the nearest ms; a frame under way at 0 starts at 0, frames wholly before it are left out
(counted, ``before_acquisition``); of rows falling on the same ms the last holds (it is the one in force after it).
The 3x4 matrix, row-major, is M = T_scanner_helmet(frame) @ inv(T_scanner_helmet(first frame)) in scanner
coordinates (mm): where the head moved since the first frame (see export/transforms.py). error: 0..1, the frame's
spread (largest distance of a sample from the frame's mean pose) against the frame thresholds -- 0 a still head, 1
a frame as long as the thresholds allow. A gap (invalid or missing samples) ends a frame; the next frame starts
at the first good sample after it: during a gap the previous line still holds, so each gap is reported, and with
``error`` 1 on a line of the last pose before the gap, so a reader weighting by error leaves it out.
"""

from __future__ import annotations

from pathlib import Path

from .options import (
    AtomicFile,
    ExportError,
    ExportOptions,
    ExportReport,
    check_out,
    frame_error,
    frames_of,
    gap_dicts,
    motion,
    prepare,
    report,
)


def write(recording: str | Path, out: str | Path, options: ExportOptions) -> ExportReport:
    out = check_out(out, options)
    p = prepare(recording, options)
    frames, gaps = frames_of(p, options)
    M = motion(frames)
    rows = [(f.start_ms, M[i], frame_error(f, options)) for i, f in enumerate(frames)]
    for g in gaps:  # the pose during a gap is unknown: a line at its start with error 1
        prev = [i for i, f in enumerate(frames) if f.stop_ms <= g.start_ms + 1e-9]
        if prev:
            rows.append((g.start_ms, M[prev[-1]], 1.0))
    rows.sort(key=lambda r: r[0])
    stops = sorted([f.stop_ms for f in frames] + [g.stop_ms for g in gaps])
    by_ms: dict[int, tuple] = {}
    before = 0
    end_ms = stops[-1] if stops else 0.0
    for k, (start_ms, m, err) in enumerate(rows):
        if start_ms < 0:
            # a row holds until the next one starts: under way at the scanner's 0 if that is after 0
            until = rows[k + 1][0] if k + 1 < len(rows) else end_ms
            if until <= 0:
                before += 1
                continue
            start_ms = 0.0
        by_ms[int(round(start_ms))] = (m, err)  # the last row of an ms holds
    if not by_ms:
        raise ExportError("no motion frame at or after the scanner's time 0: nothing for yrt-pet")
    with AtomicFile(out) as f:
        for ms in sorted(by_ms):
            m, err = by_ms[ms]
            vals = [f"{v:.6f}" for v in m[:3].reshape(-1)]
            f.write(f"{ms:d}," + ",".join(vals) + f",{err:.4f}\n")
    return report("yrt-pet", [out], p, options, frames=len(frames), gaps=gap_dicts(gaps), before_acquisition=before)
