"""``--to castor``: CASToR's involuntary (rigid) patient motion, two files beside ``OUT``, for

    castor-recon ... -g OUT.dyn -im deformationRigid:OUT.deformation.conf

(``-g`` the dynamic file, ``-im`` the involuntary-motion deformation; ``-rm`` is respiratory motion, and CASToR
refuses the two together: ``oDynamicDataManager::InitDynamicData``). Checked against CASToR 3.1.1's source
(``oDynamicDataManager::InitDynamicDataPatientMotion`` and ``DynamicSwitch``, ``iDeformationRigid``, ``oMatrix``;
docs/reconstruction.md says what was read):

* ``OUT.dyn`` -- the dynamic file: ``nb_motion_triggers`` and ``timestamp_motion_triggers``, the only keys
  CASToR reads from it for this motion (the time frames come from ``-frm`` or the data file). CASToR reads the
  trigger times into unsigned 32-bit integers and only then multiplies them by 1000 (ms): a fraction of a second
  is cut off. So triggers sit on whole seconds of the list-mode clock, the first at 0 s (CASToR refuses a file
  whose first trigger is not 0: the reference); an event uses the last trigger at or before its timestamp
  (``DynamicSwitch``). Each trigger's transform is the **mean pose over the valid samples of its second**
  ``[s, s + 1)`` (mean position; normalised mean of the sign-aligned quaternions); a trigger is written only when
  that mean moved more than the frame thresholds from the last trigger written (a still head gives one trigger).
  Within a second a walking head stays millimetres from that mean: CASToR cannot follow it closer, whatever the
  export does (docs/reconstruction.md; ``stringpose correct`` moves each event instead).
* ``OUT.deformation.conf`` -- the rigid deformation's configuration. CASToR reads the parameters from this file
  itself, after the ``Transformation_parameters:`` key, one line of ``tx,ty,tz,rA,rB,rC`` per trigger (mm,
  degrees). For each it builds the matrix it applies to the reference image, ``F = T(-t) R``,
  ``R = R_a(rA) R_b(rB) R_c(rC)`` with ``a b c`` the letters of ``Rotation_convention``, and deforms by pulling,
  ``image_n(x) = image_ref(F x)``: a line of response L of trigger n sees the reference image along ``F L``. For
  the head moved by ``M`` (export/transforms.py) ``image_n(x) = image_ref(M^-1 x)``, so each line encodes
  ``F = M^-1``: ``R = M_R^T``, ``t = M_R^T M_t``, the angles of ``M_R^T`` as ``Rz(rA) Ry(rB) Rx(rC)``
  (``Rotation_convention: ZYX``). ``Transformation_mode: 0``: each line is from the reference position (CASToR's
  help says 0 is the default, its code starts from 1 -- the previous position to this one -- so it is written
  explicitly). The reference is every format's, the first motion frame; the first line (trigger 0 s) is second
  0's pose from it -- zeros when the head was still from the first frame to the end of second 0.

Seconds without a valid sample (a gap) repeat the last trigger's transform (CASToR has no way to leave their
events out); the report lists the gaps.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..kinematics.rotations import matrix_from_quat_wxyz, quat_wxyz_from_matrix
from .frames import moved_beyond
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


def _per_second(t_ms: np.ndarray, T: np.ndarray, valid: np.ndarray) -> list[tuple[int, np.ndarray]]:
    """(whole second s, mean T_scanner_helmet over the valid samples with s <= t / 1000 < s + 1) for every
    second holding valid samples: mean position, normalised mean of the sign-aligned quaternions."""
    v = np.nonzero(valid & np.isfinite(t_ms))[0]
    if not len(v):
        return []
    sec = np.floor(t_ms[v] / 1000.0).astype(np.int64)
    q_all = quat_wxyz_from_matrix(T[v, :3, :3])
    out = []
    bounds = np.nonzero(np.diff(sec))[0] + 1
    for a, b in zip(np.concatenate([[0], bounds]), np.concatenate([bounds, [len(v)]]), strict=True):
        q = q_all[a:b].copy()
        q *= np.where(q @ q[0] < 0, -1.0, 1.0)[:, None]
        qm = q.mean(axis=0)
        Tm = np.eye(4)
        Tm[:3, :3] = matrix_from_quat_wxyz(qm / np.linalg.norm(qm))
        Tm[:3, 3] = T[v[a:b], :3, 3].mean(axis=0)
        out.append((int(sec[a]), Tm))
    return out


def write(recording: str | Path, out: str | Path, options: ExportOptions) -> ExportReport:
    out = Path(out)
    paths = [check_out(out.with_name(out.name + ext), options) for ext in (".dyn", ".deformation.conf")]
    p = prepare(recording, options)
    frames, gaps = frames_of(p, options)
    order = np.argsort(p.t_ms, kind="stable")  # seq order is time order but for a step back at a stretch
    per_s = _per_second(p.t_ms[order], p.T_scanner_helmet[order], p.samples.valid[order])
    seconds = [(s, T) for s, T in per_s if s >= 0]
    before = sum(1 for s, _ in per_s if s < 0)  # seconds of valid samples before the scanner's 0, left out
    if not seconds:
        raise ExportError("no valid sample at or after the scanner's time 0: nothing for CASToR")
    # the reference is every format's (the first motion frame, export/transforms.py), so CASToR's image is in
    # the same place as yrt-pet's and PETSIRD's; trigger 0 carries second 0's own pose (CASToR requires the
    # trigger at 0 s, not zero parameters: zeros only when the head is then where it was at the reference)
    ref = frames[0].T
    triggers = [(0, seconds[0][1] @ invert(ref))]
    last = triggers[0][1]
    for s, T in seconds[1:]:
        M = T @ invert(ref)
        d = M @ invert(last)
        ang = np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1)))
        if moved_beyond(float(np.linalg.norm(d[:3, 3])), float(ang), options.max_mm, options.max_deg,
                        options.max_eps_mm):  # fmt: skip
            triggers.append((s, M))
            last = M
    dyn, conf = paths
    with AtomicFile(dyn) as f:
        f.write(
            f"# CASToR dynamic file (involuntary patient motion), written by stringpose export: -g {dyn.name} "
            f"-im deformationRigid:{conf.name}\n"
        )
        f.write(f"nb_motion_triggers: {len(triggers)}\n")
        f.write("timestamp_motion_triggers: " + ",".join(str(s) for s, _ in triggers) + "\n")
    with AtomicFile(conf) as f:
        f.write(
            f"# CASToR rigid deformation, written by stringpose export: -g {dyn.name} "
            f"-im deformationRigid:{conf.name}\n"
        )
        f.write("Rotation_convention: ZYX\n")
        f.write("Transformation_mode: 0\n")
        f.write("Transformation_parameters:\n")
        for _, M in triggers:
            f.write(",".join(f"{v:.6f}" for v in castor_rigid_parameters(M)) + "\n")
    return report(
        "castor", list(paths), p, options, frames=len(triggers), gaps=gap_dicts(gaps), before_acquisition=before
    )
