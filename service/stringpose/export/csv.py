"""``--to csv``: every sample, with all its timestamps, one row each (sorted by seq).

Columns: seq; the core's t_ns (wall) and t_mono_ns; board_ticks; this host's rx_t_ns / rx_mono_ns at arrival;
recovered (fetched later from the core's history); time_ms on the export's clock (``clock`` column: "scanner" =
list-mode ms through the sync mapping, "board" = board clock from the first sample); the pose helmet-in-ring
(x/y/z_mm, qw..qz, a_z/a_y/a_x_deg); the helmet origin in scanner coordinates (sx/sy/sz_mm, through the
registration); residual_mm, valid, flags, calibration. Invalid samples are written too (valid = 0).
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from .options import AtomicFile, ExportOptions, ExportReport, check_out, frames_of, gap_dicts, prepare, report

COLUMNS = (
    "seq", "t_ns", "t_mono_ns", "board_ticks", "rx_t_ns", "rx_mono_ns", "recovered", "time_ms", "clock",
    "x_mm", "y_mm", "z_mm", "qw", "qx", "qy", "qz", "a_z_deg", "a_y_deg", "a_x_deg",
    "sx_mm", "sy_mm", "sz_mm", "residual_mm", "valid", "flags", "calibration",
)  # fmt: skip


def write(recording: str | Path, out: str | Path, options: ExportOptions) -> ExportReport:
    out = check_out(out, options)
    p = prepare(recording, options)
    s = p.samples
    deg = np.degrees(s.euler_zyx_rad)
    sp = p.T_scanner_helmet[:, :3, 3]
    cols = [s.seq, s.t_ns, s.t_mono_ns, s.board_ticks, s.rx_t_ns, s.rx_mono_ns, s.recovered.astype(int)]
    with AtomicFile(out) as f:
        w = csv.writer(f)
        w.writerow(COLUMNS)
        ints = np.stack(cols, axis=1).tolist()
        t = p.t_ms.tolist()
        pose = np.concatenate([s.pos_mm, s.quat_wxyz, deg, sp], axis=1).tolist()
        res, val, fl = s.residual_mm.tolist(), s.valid.astype(int).tolist(), s.flags.tolist()
        for i in range(len(s)):
            w.writerow(
                [
                    *ints[i],
                    f"{t[i]:.4f}",
                    p.clock,
                    *(f"{v:.6f}" for v in pose[i]),
                    f"{res[i]:.6f}",
                    val[i],
                    fl[i],
                    s.calibration[i],
                ]
            )
    _, gaps = frames_of(p, options)
    return report("csv", [out], p, options, gaps=gap_dicts(gaps))
