"""One frame of the console's live stream, built from ``CoreLink.snapshot()``: the latest pose (with its age as
this API received it), the strings' states, the core's loop figures and a banner that says in words whether the
pose on screen is a current, valid measurement.

Never an old pose passed off as current: a frame whose pose is older than ``stale_after_s`` (or whose core is
gone) is marked ``stale`` and its banner says so; the page then blanks the numbers. The browser also checks the
stream itself (no frame for a while = stream lost), which this module cannot see.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

from stringpose_client.messages import Flags, PoseSample, Status, flag_names

STALE_AFTER_S = 0.25  # a pose older than this (as received by the API) is not shown as current
MIN_RATE_HZ = 1.0
MAX_RATE_HZ = 60.0
DEFAULT_RATE_HZ = 30.0

# Words a person reads for each flag (the names are the wire contract's, messages.Flags).
FLAG_WORDS = {
    "NOT_HOMED": "not homed",
    "UNCALIBRATED": "designed geometry (uncalibrated)",
    "FK_NOT_CONVERGED": "forward kinematics did not converge",
    "LENGTH_OUT_OF_RANGE": "a string is outside its usable range",
    "BOARD_TIMEOUT": "the board did not answer",
    "BOARD_ERROR": "the board's reply was bad",
    "LATE": "the tick ran late",
    "SEED_RESET": "re-acquired by search (not tracked)",
    "LENGTH_JUMP": "a string reading jumped (latched until re-homed)",
    "TARED": "tared: displacement since the tare",
    "OUT_OF_WORKSPACE": "outside the workspace",
    "NEAR_SINGULAR": "next to a singular configuration",
    "AMBIGUOUS": "ambiguous: another solution of these lengths is possible",
    "AFTER_GAP": "held after a gap without readings (a string may have come off unseen)",
    "INCONSISTENT": "the strings disagree and no single one could be named",
    "STRING_EXCLUDED": "a string is left out (it disagreed with the others); the pose is theirs",
    "UNPROTECTED": "consistent, but a fault too small to see could move this pose too far",
}

# the loop's figures of a Status (also GET /api/v1/status's "loop")
LOOP_FIELDS = (
    "rate_hz",
    "target_rate_hz",
    "lateness_p50_us",
    "lateness_p99_us",
    "lateness_max_us",
    "missed_ticks",
    "late_ticks",
    "board_timeouts",
    "board_errors",
    "fk_failures",
    "valid_fraction",
)

STATUS_FIELDS = LOOP_FIELDS + (
    "homed",
    "homing_mode",
    "calibration",
    "board_link",
    "uncalibrated",
    "tared",
    "length_jump_latched",
    "homing_lost_reason",
    "fk_p50_us",
    "fk_p99_us",
    "realtime",
)


@dataclass(frozen=True)
class LengthWindow:
    """The encoders' usable window (``encoder.min_length_mm`` .. ``max_length_mm``, raw homed readings)."""

    min_length_mm: float
    max_length_mm: float


def _finite(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def string_states(pose: PoseSample | None, status: Status | None, window: LengthWindow) -> list[dict[str, Any]]:
    """Each string's state for the 3D view and the table: ``not_homed``, ``jump_latched``, ``excluded`` (left out of
    the pose: it disagreed with the others), ``inconsistent`` (over its tolerance at this reading, nobody named),
    ``out_of_range`` or ``in_range``; with its length and, on a rig of seven or eight, its residual (mm).

    Every string of the sample: six, or the sample's ``n_strings``. The core reports the length-jump latch for the
    rig, not per string, so a latch marks every string."""
    flags = pose.flags if pose is not None else 0
    homed = (status.homed if status is not None else not flags & Flags.NOT_HOMED) and not flags & Flags.NOT_HOMED
    latched = bool(flags & Flags.LENGTH_JUMP) or bool(status is not None and status.length_jump_latched)
    n = int(getattr(pose, "n_strings", 6)) if pose is not None else 6
    lengths = [] if pose is None else (pose.lengths_mm if n <= 6 else pose.string_lengths_mm)
    out = []
    for i in range(n):
        length = None if pose is None else _finite(lengths[i])
        excluded = n > 6 and bool(pose.string_excluded[i])  # type: ignore[union-attr]
        inconsistent = n > 6 and bool(pose.string_inconsistent[i])  # type: ignore[union-attr]
        if pose is None or not homed:
            state = "not_homed"
        elif latched:
            state = "jump_latched"
        elif excluded:
            state = "excluded"
        elif inconsistent:
            state = "inconsistent"
        elif length is None or not window.min_length_mm <= length <= window.max_length_mm:
            state = "out_of_range"
        else:
            state = "in_range"
        row: dict[str, Any] = {"leg": i + 1, "state": state, "length_mm": length}
        if n > 6:
            row["residual_mm"] = _finite(pose.string_residual_mm[i])  # type: ignore[union-attr]
        out.append(row)
    return out


def pose_fields(pose: PoseSample, age_s: float | None) -> dict[str, Any]:
    names = flag_names(pose.flags)
    return {
        "seq": pose.seq,
        "age_s": age_s,
        "t_ns": pose.t_ns,
        "valid": pose.valid,
        "flags": pose.flags,
        "flag_names": names,
        "flag_words": [FLAG_WORDS.get(n, n.lower()) for n in names],
        "pos_mm": [_finite(v) for v in pose.pos_mm],
        "euler_zyx_deg": [None if _finite(v) is None else math.degrees(v) for v in pose.euler_zyx_rad],
        "quat_wxyz": [_finite(v) for v in pose.quat_wxyz],
        "lengths_mm": [_finite(v) for v in pose.lengths_mm],
        "residual_mm": _finite(pose.residual_mm),
        "iterations": pose.iterations,
        "calibration": pose.calibration,
    }


def banner(snap: dict[str, Any], stale_after_s: float) -> dict[str, Any]:
    """``{level, state, text}``: level ``ok`` / ``warn`` / ``bad``; state one of ``no_link``, ``core_gone``,
    ``no_sample``, ``stale``, ``ambiguous``, ``invalid``, ``valid``. Anything but ``valid`` means: no measurement."""
    pose: PoseSample | None = snap["pose"]
    age = snap["pose_age_s"]
    if not snap.get("zenoh_connected", True):
        why = snap.get("zenoh_error") or "connecting"
        return {"level": "bad", "state": "no_link", "text": f"NO LINK: the API is not connected to Zenoh ({why})"}
    if not snap["core_alive"]:
        return {
            "level": "bad",
            "state": "core_gone",
            "text": "CORE GONE: no core is running (its liveliness token is absent)",
        }
    if pose is None:
        return {"level": "bad", "state": "no_sample", "text": "NO POSE: the API has received no pose sample yet"}
    if age is None or age > stale_after_s:
        old = "of unknown age" if age is None else f"{age:.1f} s old"
        return {
            "level": "bad",
            "state": "stale",
            "text": f"STALE: the last pose sample is {old}; nothing shown is current",
        }
    if pose.flags & Flags.AMBIGUOUS:
        return {
            "level": "bad",
            "state": "ambiguous",
            "text": "AMBIGUOUS: these lengths have another solution in the workspace; the pose is no measurement",
        }
    if not pose.valid:
        words = [FLAG_WORDS.get(n, n) for n in flag_names(pose.flags)]
        return {"level": "bad", "state": "invalid", "text": "INVALID: " + ("; ".join(words) or "flags set")}
    extra = [FLAG_WORDS[n] for n in flag_names(pose.flags) if n in ("UNCALIBRATED", "TARED", "STRING_EXCLUDED")]
    return {
        "level": "warn" if extra else "ok",
        "state": "valid",
        "text": "VALID" + (": " + "; ".join(extra) if extra else ""),
    }


def build_frame(
    snap: dict[str, Any],
    window: LengthWindow,
    *,
    stale_after_s: float = STALE_AFTER_S,
    now_ns: int | None = None,
) -> dict[str, Any]:
    """One stream frame (a JSON-ready dict) from ``CoreLink.snapshot()``."""
    pose: PoseSample | None = snap["pose"]
    status: Status | None = snap["status"]
    b = banner(snap, stale_after_s)
    stale = b["state"] in ("no_link", "core_gone", "no_sample", "stale")
    return {
        "t_ns": time.time_ns() if now_ns is None else now_ns,
        "core_alive": snap["core_alive"],
        "samples_received": snap["pose_count"],
        "stale": stale,
        "stale_after_s": stale_after_s,
        "banner": b,
        "pose": None if pose is None else pose_fields(pose, snap["pose_age_s"]),
        "strings": string_states(pose, status, window),
        "status": None if status is None else {k: getattr(status, k) for k in STATUS_FIELDS},
        "status_age_s": snap["status_age_s"],
    }
