"""Each reconstruction format's motion applied to list-mode events exactly as its consumer's source applies it --
own code, following the rules read in their sources (docs/reconstruction.md has the citations) -- so the phantom
can judge an export without running the program.

Every function takes the events' list-mode times ``t_ms`` (float; the stamp a scanner writes is ``floor(t_ms)``
whole ms) and the end points of their lines ``p1, p2`` ((n, 3), scanner coordinates, mm), and returns the end
points as the consumer moves them into its one reconstructed image.

* :func:`yrt_pet` -- yrt-pet's motion file. ``LORMotion::readFromFile``: per line an unsigned integer of ms, 12
  floats and the error, separated by commas or spaces, anything else on the line and it is skipped (so is a line
  whose first field is not an integer). ``ListMode::addLORMotion``: an event takes the line whose
  ``[start_k, start_k+1)`` holds its ms stamp, the last line to the end; before the first line, none (the
  identity, ``ProjectionData::getTransformOfMotionFrame``). ``ProjectionData::getLOR``: both end points
  ``p' = R p + t``. The error column is not used.
* :func:`castor` -- CASToR's ``-g DYN -im deformationRigid:CONF``. ``oDynamicDataManager::
  InitDynamicDataPatientMotion``: ``nb_motion_triggers``, ``timestamp_motion_triggers`` read as unsigned integers
  and then times 1000 (ms); ``DynamicSwitch``: an event uses the last trigger at or before its stamp.
  ``iDeformationRigid``: ``Rotation_convention`` (default XYZ), ``Transformation_mode`` (0 each line from the
  reference, 1 -- the code's default -- chained from the previous), six numbers a line after
  ``Transformation_parameters:``; ``F = T(-t) R_a(rA) R_b(rB) R_c(rC)`` (degrees, active rotations); the image is
  pulled through F, ``image_n(x) = image_ref(F x)``, so a line L of trigger n sees the reference image along ``F L``.
* :func:`petsird` -- PETSIRD's ``GantryMovementTimeBlock``: the gantry stationary from a block's start until the
  next block (``petsird/types.py``); its transform maps the ScannerGeometry's coordinates to the reference
  position, ``matrix @ [c, 1]``: both end points moved by the block in force (before the first block: the
  reference, unmoved).
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np

_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_YRT_LINE = re.compile(rf"^(\d+)((?:[ ,]+{_NUM}){{13}})\s*$")


def _apply(A: np.ndarray, idx: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Points p (n, 3) moved by A[idx] (m, 4, 4); idx -1: unmoved."""
    out = np.array(p, dtype=np.float64, copy=True)
    m = idx >= 0
    if m.any():
        B = A[idx[m]]
        out[m] = np.einsum("nij,nj->ni", B[:, :3, :3], p[m]) + B[:, :3, 3]
    return out


def read_yrt_pet(text: str) -> tuple[np.ndarray, np.ndarray]:
    """(starts (k,) int, matrices (k, 4, 4)) of the lines yrt-pet keeps."""
    starts, mats = [], []
    for line in text.splitlines():
        m = _YRT_LINE.match(line.strip())
        if not m:
            continue  # yrt-pet skips it (with a message)
        vals = [float(v) for v in re.split(r"[ ,]+", m.group(2).strip(" ,"))]
        M = np.eye(4)
        M[:3] = np.asarray(vals[:12]).reshape(3, 4)
        starts.append(int(m.group(1)))
        mats.append(M)
    return np.asarray(starts, dtype=np.int64), np.asarray(mats).reshape(-1, 4, 4)


def yrt_pet(text: str, t_ms: np.ndarray, p1: np.ndarray, p2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    starts, mats = read_yrt_pet(text)
    stamp = np.floor(t_ms).astype(np.int64)
    k = np.searchsorted(starts, stamp, side="right") - 1  # -1: before the first line, the identity
    return _apply(mats, k, p1), _apply(mats, k, p2)


def _rot(axis: str, deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return {
        "X": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
        "Y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
        "Z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]),
    }[axis.upper()]


def read_castor(dyn_text: str, conf_text: str) -> tuple[np.ndarray, np.ndarray]:
    """(trigger times (k,) ms, F (k, 4, 4)) as CASToR builds them."""

    def keys(text):
        out = {}
        for ln in text.splitlines():
            if ":" in ln and not ln.lstrip().startswith("#"):
                k, v = ln.split(":", 1)
                out[k.strip()] = v.strip()
        return out

    d = keys(dyn_text)
    n = int(d["nb_motion_triggers"])
    trig = [int(float(v)) for v in d["timestamp_motion_triggers"].split(",")][:n]  # uint32 seconds
    trig_ms = np.asarray(trig, dtype=np.int64) * 1000
    if trig_ms[0] != 0:
        raise ValueError("CASToR refuses a first motion trigger other than 0")
    c = keys(conf_text)
    conv = c.get("Rotation_convention", "XYZ")
    mode = int(c.get("Transformation_mode", "1"))
    lines = [ln.strip() for ln in conf_text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    i = next(k for k, ln in enumerate(lines) if ln.startswith("Transformation_parameters:"))
    F = []
    for ln in lines[i + 1 : i + 1 + n]:
        tx, ty, tz, ra, rb, rc = (float(v) for v in ln.split(","))
        R = np.eye(4)
        R[:3, :3] = _rot(conv[0], ra) @ _rot(conv[1], rb) @ _rot(conv[2], rc)
        T = np.eye(4)
        T[:3, 3] = [-tx, -ty, -tz]
        Fk = T @ R
        F.append(Fk if mode == 0 or not F else Fk @ F[-1])
    return trig_ms, np.asarray(F)


def castor(dyn_text: str, conf_text: str, t_ms, p1, p2) -> tuple[np.ndarray, np.ndarray]:
    trig_ms, F = read_castor(dyn_text, conf_text)
    stamp = np.floor(t_ms).astype(np.int64)
    k = np.searchsorted(trig_ms, stamp, side="right") - 1  # the last trigger at or before the stamp
    return _apply(F, k, p1), _apply(F, k, p2)


def read_petsird(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(block starts (k,) ms, matrices (k, 4, 4)) of the GantryMovementTimeBlocks (module type 0)."""
    import petsird

    starts, mats = [], []
    with petsird.BinaryPETSIRDReader(str(path)) as r:
        r.read_header()
        for b in r.read_time_blocks():
            if isinstance(b, petsird.TimeBlock.GantryMovementTimeBlock):
                M = np.eye(4)
                M[:3] = b.value.transforms[0].matrix.astype(np.float64)
                starts.append(int(b.value.time_interval.start))
                mats.append(M)
    order = np.argsort(starts, kind="stable")
    return np.asarray(starts, dtype=np.int64)[order], np.asarray(mats).reshape(-1, 4, 4)[order]


def petsird(path: str | Path, t_ms, p1, p2) -> tuple[np.ndarray, np.ndarray]:
    starts, mats = read_petsird(path)
    stamp = np.floor(t_ms).astype(np.int64)
    k = np.searchsorted(starts, stamp, side="right") - 1
    return _apply(mats, k, p1), _apply(mats, k, p2)
