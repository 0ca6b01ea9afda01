"""``--to castor``: CASToR's involuntary (rigid) patient motion, two files beside ``OUT``.

Checked against CASToR 3.1.1's source (``oDynamicDataManager::InitDynamicDataPatientMotion``,
``iDeformationRigid``, ``oMatrix``; docs/reconstruction.md says what was read):

* ``OUT.dyn`` -- the dynamic file for ``-im``: one time frame spanning the export, ``nb_motion_triggers`` and
  ``timestamp_motion_triggers``. CASToR reads the trigger times into unsigned 32-bit integers and only then
  multiplies them by 1000 (ms): a fraction of a second is cut off. So triggers sit on whole seconds of the
  list-mode clock, the first at 0 s (CASToR refuses a file whose first trigger is not 0: the reference). Each
  trigger's transform is the mean pose over its second; a trigger is written only when that mean moved more than
  the frame thresholds from the last trigger written (a still head gives one trigger).
* ``OUT.deformation.conf`` -- the rigid deformation's configuration (pass it to ``-rm deformationRigid:FILE``).
  CASToR reads the parameters from this file itself, after the ``Transformation_parameters:`` key, one line of
  ``tx,ty,tz,rA,rB,rC`` per trigger (mm, degrees). For each it builds the matrix it applies to the reference
  image, ``F = T(-t) R``, ``R = R_a(rA) R_b(rB) R_c(rC)`` with ``a b c`` the letters of ``Rotation_convention``,
  and deforms by pulling, ``image_n(x) = image_ref(F x)``. For the head moved by ``M`` (export/transforms.py)
  ``image_n(x) = image_ref(M^-1 x)``, so each line encodes ``F = M^-1``: ``R = M_R^T``, ``t = M_R^T M_t``, the
  angles of ``M_R^T`` as ``Rz(rA) Ry(rB) Rx(rC)`` (``Rotation_convention: ZYX``). ``Transformation_mode: 0``: each
  line is from the reference position (CASToR's help says 0 is the default, its code starts from 1 -- the
  previous position to this one -- so it is written explicitly). The first line is the reference: zeros.

Seconds without a valid sample (a gap) repeat the last trigger's transform; the report lists the gaps.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .frames import Frame, moved_beyond
from .options import (
    AtomicFile,
    ExportError,
    ExportOptions,
    ExportReport,
    check_out,
    frames_of,
    gap_dicts,
    prepare,
    report,
)
from .transforms import euler_zyx_deg, invert


def castor_rigid_parameters(M: np.ndarray) -> np.ndarray:
    """The head's motion ``M`` (4x4) -> CASToR's ``tx,ty,tz,rA,rB,rC`` (mm, degrees; ``Rotation_convention: ZYX``)
    of the matrix it applies to the reference image, ``F = T(-t) Rz(rA) Ry(rB) Rx(rC) = M^-1``."""
    RT = M[:3, :3].T
    t = RT @ M[:3, 3]
    F = np.eye(4)
    F[:3, :3] = RT
    az, ay, ax = euler_zyx_deg(F)
    return np.array([t[0], t[1], t[2], az, ay, ax])


def _per_second(frames: list[Frame]) -> list[tuple[int, np.ndarray]]:
    """(whole second, mean T over the frames' samples within it) for every second holding valid samples."""
    acc: dict[int, list[tuple[float, np.ndarray]]] = {}
    for f in frames:
        s = int(np.floor(f.start_ms / 1000.0))
        acc.setdefault(s, []).append((f.n_samples, f.T))
    out = []
    for s in sorted(acc):
        w = np.array([a for a, _ in acc[s]], dtype=np.float64)
        Ts = np.stack([T for _, T in acc[s]])
        Tm = np.eye(4)
        Tm[:3, 3] = (w[:, None] * Ts[:, :3, 3]).sum(axis=0) / w.sum()
        u, _, vt = np.linalg.svd((w[:, None, None] * Ts[:, :3, :3]).sum(axis=0))
        Tm[:3, :3] = u @ np.diag([1, 1, np.sign(np.linalg.det(u @ vt))]) @ vt
        out.append((s, Tm))
    return out


def write(recording: str | Path, out: str | Path, options: ExportOptions) -> ExportReport:
    out = Path(out)
    paths = [check_out(out.with_name(out.name + ext), options) for ext in (".dyn", ".deformation.conf")]
    p = prepare(recording, options)
    frames, gaps = frames_of(p, options)
    seconds = [(s, T) for s, T in _per_second(frames) if s >= 0]
    before = sum(1 for f in frames if f.start_ms < 0)
    if not seconds:
        raise ExportError("no valid sample at or after the scanner's time 0: nothing for CASToR")
    ref = seconds[0][1]
    triggers = [(0, np.eye(4))]
    last = np.eye(4)
    for s, T in seconds[1:]:
        M = T @ invert(ref)
        d = M @ invert(last)
        ang = np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1)))
        if moved_beyond(float(np.linalg.norm(d[:3, 3])), float(ang), options.max_mm, options.max_deg,
                        options.max_eps_mm):  # fmt: skip
            triggers.append((s, M))
            last = M
    end_s = int(np.ceil(max(f.stop_ms for f in frames) / 1000.0))
    dyn, conf = paths
    with AtomicFile(dyn) as f:
        f.write("# CASToR dynamic file for -im (involuntary patient motion), written by stringpose export\n")
        f.write("nb_frames: 1\n")
        f.write("time_start_frame: 0\n")
        f.write(f"duration_frame: {max(end_s, 1)}\n")
        f.write(f"nb_motion_triggers: {len(triggers)}\n")
        f.write("timestamp_motion_triggers: " + ",".join(str(s) for s, _ in triggers) + "\n")
    with AtomicFile(conf) as f:
        f.write("# CASToR rigid deformation (-rm deformationRigid:this file), written by stringpose export\n")
        f.write("Rotation_convention: ZYX\n")
        f.write("Transformation_mode: 0\n")
        f.write("Transformation_parameters:\n")
        for _, M in triggers:
            f.write(",".join(f"{v:.6f}" for v in castor_rigid_parameters(M)) + "\n")
    return report(
        "castor", list(paths), p, options, frames=len(triggers), gaps=gap_dicts(gaps), before_acquisition=before
    )
