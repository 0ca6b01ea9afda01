"""``--to yrt-pet``: yrt-pet's CSV motion file, one motion frame a line.

``start_ms, r00, r01, r02, t0_mm, r10, r11, r12, t1_mm, r20, r21, r22, t2_mm, error`` -- no header line.

What yrt-pet does with it (YaleBioImaging/yrt-pet at commit ec8cf3b, v2.0.4-4; docs/reconstruction.md):

* ``LORMotion::readFromFile`` (``src/datastruct/projection/LORMotion.cpp``) reads ``start_ms`` into an unsigned
  32-bit integer (``timestamp_t``, ms, ``include/yrt-pet/utils/Types.hpp``), then 12 floats and the error,
  separated by commas or spaces, and skips a line with anything left over. So starts are **whole, non-negative
  ms**: "2500.000" would have its ".000" read as r00 and the line dropped as too long.
* ``ListMode::addLORMotion`` (``src/datastruct/projection/ListMode.cpp``) gives each event the line ``k`` whose
  ``[start_k, start_k+1)`` holds its list-mode timestamp (the last line holds to the end; events before the
  first line get no transform, the identity).
* ``ProjectionData::getLOR`` (``src/datastruct/projection/ProjectionData.cpp``) moves **both end points** of the
  event's line of response by that line's matrix, ``p' = R p + t``, in scanner coordinates (mm), and projects
  into the one reference image. The matrix must therefore take an event detected at t back to where the head was
  at the reference: it is ``M(t)^-1`` (export/transforms.py), the inverse of the head's motion. (The first round
  wrote ``M``: the phantom measured the corrected image worse than an uncorrected one.)
* ``error`` is read and stored, but no reconstruction code uses it (only the Python binding's ``getError``): a
  line is never weighted out. During a gap (invalid or missing samples) yrt-pet goes on using the line in force:
  the export writes a line at the gap's start with the last pose before it and ``error`` 1, so the file says
  where the pose is unknown, but yrt-pet corrects the gap's events with that held pose all the same. To leave
  them out, correct the list mode itself (``stringpose correct --invalid drop``) or frame the reconstruction
  around the gaps (the report lists them).

Starts are rounded to the nearest ms; a frame under way at 0 starts at 0, frames wholly before it are left out
(counted, ``before_acquisition``); of rows falling on the same ms the last holds (it is the one in force after it).
The 3x4 matrix, row-major, is ``M^-1`` with M = T_scanner_helmet(frame) @ inv(T_scanner_helmet(first frame)).
error: 0..1, the frame's spread (largest distance of a sample from the frame's mean pose) against the frame
thresholds -- 0 a still head, 1 a frame as long as the thresholds allow, or a gap.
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
from .transforms import invert


def write(recording: str | Path, out: str | Path, options: ExportOptions) -> ExportReport:
    out = check_out(out, options)
    p = prepare(recording, options)
    frames, gaps = frames_of(p, options)
    M = invert(motion(frames))  # yrt-pet moves each event's LOR by the matrix: back to the reference
    rows = [(f.start_ms, M[i], frame_error(f, options)) for i, f in enumerate(frames)]
    for g in gaps:  # the pose during a gap is unknown: a line at its start with error 1
        prev = [i for i, f in enumerate(frames) if f.stop_ms <= g.start_ms + 1e-9]
        if prev:
            rows.append((g.start_ms, M[prev[-1]], 1.0))  # held: yrt-pet ignores error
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
