"""Commands of the core (Zenoh queryables ``stringpose/<rig>/cmd/<verb>``): parsing, validation, application.

Every command payload is a msgpack map (``messages.encode_map``; a missing ``v`` is accepted, another version is
refused); every reply is a msgpack map ``{"ok": true, ...}`` or ``{"ok": false, "error": "..."}``. A refused
command changes nothing.

Payloads and replies:

``activate_calibration``  ``{id: str, geometry: {name, legs: [{B_mm: [3], H_mm: [3], dL_mm, length_scale?,
    guide_radius_mm?, guide_axis?, length_error_bound_mm? (seven or eight strings)}] x n}}``
    -> ``{ok, id, previous, uncalibrated}``. ``{id: "designed"}`` without a geometry goes back to the designed
    geometry (samples flagged UNCALIBRATED). The geometry is validated (shape, finite, plausible sizes, the
    nominal pose inside the encoders' window, a well-conditioned Jacobian, FK round trip at nominal) before it
    is swapped in, atomically between two ticks.
``homing``  ``{action: "enter" | "leave" | "set_offsets" | "clear", offsets_counts: [6 ints] (set_offsets)}``
    -> ``{ok, homed, homing_mode, offsets_counts}``. In homing mode samples are flagged NOT_HOMED (invalid) and
    raw counts are published on ``/counts`` every tick. ``set_offsets`` is refused when, with the current
    counts, the offsets would put a reading outside ``[0, range_mm]``.
``tare``  ``{action: "set" | "clear"}`` -> ``{ok, tared, tare_pose}``. ``set`` needs the latest sample valid;
    from then on poses are the displacement ``D = T_now @ inv(T_tare)`` (ring frame) and flagged TARED.
``counters``  ``{latches?: bool (default true)}`` -> ``{ok, counters, loop, board, counts, index_live,
    abs_counts, latch_counter, latched_counts, homed, homing_mode, ...}``; also ``index_source`` ("latch" |
    "live") and ``index_watch`` (the first index pulses seen on the live I bit in homing mode; a stock board's
    only source: ``stringpose.fpga.index_watch``).
"""

from __future__ import annotations

import math
from collections.abc import Generator, Iterator
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np
from pydantic import ValidationError

from stringpose_client.messages import (
    WIRE_VERSION,
    ActivateCalibrationCommand,
    CountersCommand,
    HomingCommand,
    TareCommand,
)

from ..config import GeometryFile
from ..kinematics.fk import CONVERGED, STATUS_NAMES, ForwardKinematics
from ..kinematics.geometry import N_LEGS, Geometry
from ..kinematics.ik import inverse_jacobian, lengths_from_pose
from ..kinematics.pose import NOMINAL_POSE
from ..kinematics.redundant import RedundantFk
from .acquisition import Acquisition, ActiveCalibration, tare_from_pose

DESIGNED_ID = "designed"
MAX_ID_LEN = 128
MAX_COORD_MM = 1000.0
MAX_DL_MM = 50.0
MAX_JACOBIAN_CONDITION = 1e4
MAX_OFFSET_ABS = 2**40


class CommandError(ValueError):
    """A refused command; the message says what was wrong, with the value, and what to do."""


def decode_command(payload: bytes | bytearray | memoryview | None, verb: str) -> dict[str, Any]:
    """msgpack payload -> map (empty payload -> {}). Raises CommandError."""
    if payload is None or len(payload) == 0:
        return {}
    try:
        m = msgpack.unpackb(bytes(payload), raw=False, strict_map_key=True)
    except Exception as exc:
        raise CommandError(f"{verb}: payload is not valid msgpack ({exc}); send a msgpack map") from None
    if not isinstance(m, dict):
        raise CommandError(f"{verb}: payload must be a msgpack map, got {type(m).__name__}")
    v = m.pop("v", WIRE_VERSION)
    if v != WIRE_VERSION:
        raise CommandError(f"{verb}: wire version {v!r} is not supported; this core speaks v{WIRE_VERSION}")
    return m


def _only_keys(m: dict[str, Any], allowed: set[str], verb: str) -> None:
    extra = set(m) - allowed
    if extra:
        raise CommandError(f"{verb}: unknown field(s) {sorted(extra)}; allowed: {sorted(allowed)}")


# ---------------------------------------------------------------- activate_calibration
@dataclass(frozen=True)
class CalibrationRequest:
    id: str
    geometry: Geometry
    uncalibrated: bool


def check_geometry(geometry: Geometry, min_length_mm: float, max_length_mm: float, n_strings: int = 6) -> None:
    """Plausibility of a geometry for this rig (of ``n_strings``); raises CommandError saying what is wrong."""
    for _ in check_geometry_steps(geometry, min_length_mm, max_length_mm, n_strings):
        pass


def check_geometry_steps(
    geometry: Geometry, min_length_mm: float, max_length_mm: float, n_strings: int = 6
) -> Iterator[None]:
    """check_geometry as a generator: it yields between its steps (each well under 0.2 ms), so the core can run
    it between ticks, one step per tick, in its loop thread."""
    if geometry.n_legs != n_strings:
        # the board reads as many channels as the rig has strings (board.channels): another count cannot be solved
        raise CommandError(
            f"activate_calibration: geometry {geometry.name!r} has {geometry.n_legs} strings; this rig has "
            f"{n_strings} (board.channels, rig.designed_geometry)"
        )
    coords = np.concatenate([geometry.base_mm.ravel(), geometry.helmet_mm.ravel()])
    worst = float(np.max(np.abs(coords)))
    if worst > MAX_COORD_MM:
        raise CommandError(
            f"activate_calibration: an attachment point coordinate is {worst:.1f} mm from the origin "
            f"(limit {MAX_COORD_MM:.0f} mm); coordinates are in mm in the ring and helmet frames"
        )
    dl = np.abs(geometry.dl_mm)
    if float(dl.max()) > MAX_DL_MM:
        leg = int(np.argmax(dl)) + 1
        raise CommandError(
            f"activate_calibration: dL of leg {leg} is {geometry.dl_mm[leg - 1]:.2f} mm (limit +-{MAX_DL_MM:.0f} mm); "
            "dL is the string length offset in mm"
        )
    yield
    raw = (lengths_from_pose(NOMINAL_POSE, geometry) - geometry.dl_mm) / geometry.length_scale
    for i, r in enumerate(raw.tolist()):
        if not (min_length_mm <= r <= max_length_mm):
            raise CommandError(
                f"activate_calibration: at the nominal pose leg {i + 1} would read {r:.2f} mm, outside the encoder "
                f"window [{min_length_mm}, {max_length_mm}] mm; check the leg order and units of the geometry"
            )
    yield
    J = inverse_jacobian(NOMINAL_POSE, geometry)
    yield
    cond = float(np.linalg.cond(J))
    if not math.isfinite(cond) or cond > MAX_JACOBIAN_CONDITION:
        raise CommandError(
            f"activate_calibration: the geometry is (nearly) singular at the nominal pose (Jacobian condition "
            f"number {cond:.3g} > {MAX_JACOBIAN_CONDITION:.0g}); FK would be meaningless -- check the points"
        )
    yield
    _check_fk_round_trip(geometry)


def _check_fk_round_trip(geometry: Geometry) -> None:
    """CommandError unless FK recovers a test pose near nominal from its own lengths (the tick's FK for this
    geometry: least squares over every string for seven or eight, the six-string solve otherwise)."""
    probe = np.array([2.0, -1.5, 1.0, 0.02, -0.015, 0.01])
    if geometry.n_legs > 6:  # the least squares ends at its minimum, guided or not (its exit guides applied)
        st, pose, _r = RedundantFk(geometry).lsq(lengths_from_pose(probe, geometry))
        converged, status_name = st == CONVERGED, STATUS_NAMES.get(st, str(st))
    else:
        # the tick's own FK at its production tolerance (with an exit guide it takes one more Newton step once
        # converged: kinematics/fk.py ``_polish``)
        res = ForwardKinematics(geometry).solve(lengths_from_pose(probe, geometry), None)
        converged, pose, status_name = res.converged, res.pose, res.status_name
    if not converged or float(np.max(np.abs(pose - probe))) > 1e-3:
        raise CommandError(
            f"activate_calibration: FK does not recover a test pose near nominal with this geometry "
            f"(status {status_name}); the geometry is not usable"
        )


def parse_activate_calibration(
    m: dict[str, Any], designed: Geometry, min_length_mm: float = 2.0, max_length_mm: float = 198.0
) -> CalibrationRequest:
    """The whole validation at once (tests, tools); the core runs ``activate_calibration_steps`` instead."""
    steps = activate_calibration_steps(m, designed, min_length_mm, max_length_mm)
    while True:
        try:
            next(steps)
        except StopIteration as stop:
            return stop.value


def activate_calibration_steps(
    m: dict[str, Any], designed: Geometry, min_length_mm: float = 2.0, max_length_mm: float = 198.0
) -> Generator[None, None, CalibrationRequest]:
    """Validate an activate_calibration payload step by step (yields between steps); returns the request or
    raises CommandError."""
    verb = ActivateCalibrationCommand.VERB
    _only_keys(m, ActivateCalibrationCommand.fields(), verb)
    cmd = ActivateCalibrationCommand.from_map(m)
    cal_id = cmd.id
    if not isinstance(cal_id, str) or not cal_id or len(cal_id) > MAX_ID_LEN or not cal_id.isprintable():
        raise CommandError(
            f"{verb}: id must be a non-empty printable string of at most {MAX_ID_LEN} characters, got {cal_id!r}"
        )
    g = cmd.geometry
    if g is None:
        if cal_id == DESIGNED_ID:
            return CalibrationRequest(DESIGNED_ID, designed.with_name(DESIGNED_ID), True)
        raise CommandError(
            f"{verb}: geometry is missing for id {cal_id!r}; send {{id, geometry: {{name, legs: [6 x {{B_mm, H_mm, "
            f"dL_mm}}]}}}}, or id 'designed' alone to go back to the designed geometry"
        )
    if not isinstance(g, dict):
        raise CommandError(f"{verb}: geometry must be a map {{name, legs}}, got {type(g).__name__}")
    g = {"name": cal_id, **g}
    try:
        geometry = GeometryFile.model_validate(g).to_geometry()
    except ValidationError as exc:
        errs = "; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors()[:4])
        raise CommandError(
            f"{verb}: geometry is malformed ({errs}); expected 6 legs of {{B_mm, H_mm, dL_mm}}"
        ) from None
    except ValueError as exc:
        raise CommandError(f"{verb}: geometry is malformed ({exc})") from None
    yield
    yield from check_geometry_steps(geometry, min_length_mm, max_length_mm, designed.n_legs)
    return CalibrationRequest(cal_id, geometry.with_name(cal_id), False)


def apply_calibration(acq: Acquisition, req: CalibrationRequest, prepared: ActiveCalibration | None = None) -> dict:
    """Swap the active calibration (one assignment: atomic between two ticks)."""
    prev = acq.calibration.id
    acq.calibration = prepared or ActiveCalibration.from_geometry(req.id, req.geometry, req.uncalibrated)
    return {"ok": True, "id": req.id, "previous": prev, "uncalibrated": req.uncalibrated}


# ---------------------------------------------------------------- homing
# a parsed homing command: the wire type, its values checked (set_offsets: offsets_counts a tuple of 6 ints;
# reset_sentinel the marker armed when homing began, see core.runtime)
HomingRequest = HomingCommand


HOMING_ACTIONS = ("enter", "leave", "set_offsets", "clear")


def parse_homing(m: dict[str, Any], n_strings: int = N_LEGS) -> HomingRequest:
    verb = HomingCommand.VERB
    _only_keys(m, HomingCommand.fields(), verb)
    cmd = HomingCommand.from_map(m)
    action = cmd.action
    if action not in HOMING_ACTIONS:
        raise CommandError(f"{verb}: action must be one of {list(HOMING_ACTIONS)}, got {action!r}")
    off = cmd.offsets_counts
    marker = cmd.reset_sentinel
    if action != "set_offsets":
        if off is not None or marker is not None:
            raise CommandError(
                f"{verb}: offsets_counts and reset_sentinel are only for action 'set_offsets', not {action!r}"
            )
        return HomingRequest(action)
    if marker is not None and (isinstance(marker, bool) or not isinstance(marker, int) or abs(marker) >= 1 << 23):
        raise CommandError(
            f"{verb}: reset_sentinel = {marker!r} is not a 24-bit signed position; pass the marker the core gave "
            "in its reply to action 'enter' (or leave it out)"
        )
    if not isinstance(off, list | tuple) or len(off) != n_strings:
        raise CommandError(
            f"{verb}: set_offsets needs offsets_counts, a list of {n_strings} integers (counts), got {off!r}"
        )
    for i, v in enumerate(off):
        if isinstance(v, bool) or not isinstance(v, int) or abs(v) > MAX_OFFSET_ABS:
            raise CommandError(
                f"{verb}: offsets_counts[{i}] = {v!r} is not an integer count (|value| <= 2**40); "
                "offsets are whole encoder counts: absolute_count = board_count + offset"
            )
    return HomingRequest(action, tuple(int(v) for v in off), marker)


def homing_state(acq: Acquisition) -> dict[str, Any]:
    off = acq.offsets_counts
    return {
        "homed": acq.homed,
        "homing_mode": acq.homing_mode,
        "offsets_counts": None if off is None else [int(v) for v in off],
    }


def apply_homing(acq: Acquisition, req: HomingRequest, range_mm: float = 200.0) -> dict:
    """Apply a parsed homing request; raises CommandError (nothing changed) when it cannot be applied."""
    if req.action == "enter":
        acq.homing_mode = True
        acq.reset_references()
    elif req.action == "leave":
        acq.homing_mode = False
        acq.reset_references()
    elif req.action == "clear":
        acq.clear_offsets()
    else:
        off = np.asarray(req.offsets_counts, dtype=np.int64)
        n = acq.n_strings
        if off.shape != (n,):
            raise CommandError(f"homing: set_offsets needs {n} offsets on this rig, got {off.shape[0]}")
        counts = acq.last.counts
        if len(counts) == n and acq.last.t_mono_ns:
            readings = (np.asarray(counts, dtype=np.int64) + off + 0.5) / acq.limits.counts_per_mm
            bad = [i for i in range(n) if not (0.0 <= readings[i] <= range_mm)]
            if bad:
                i = bad[0]
                raise CommandError(
                    f"homing: with offset {int(off[i])} leg {i + 1} would read {readings[i]:.2f} mm now (board count "
                    f"{int(counts[i])}), outside the encoder's 0..{range_mm:.0f} mm; offsets were not changed -- "
                    "recompute them from the index latches (absolute = board count + offset)"
                )
        acq.set_offsets(off)
    return {"ok": True, **homing_state(acq)}


# ---------------------------------------------------------------- tare
def parse_tare(m: dict[str, Any]) -> str:
    _only_keys(m, TareCommand.fields(), TareCommand.VERB)
    action = TareCommand.from_map(m).action
    if action not in ("set", "clear"):
        raise CommandError(f"tare: action must be 'set' or 'clear', got {action!r}")
    return action


def apply_tare(acq: Acquisition, action: str) -> dict:
    if action == "clear":
        acq.tare = None
        return {"ok": True, "tared": False, "tare_pose": None}
    last = acq.last
    pose = acq.pose_untared
    if not last.valid or len(pose) != 6:
        raise CommandError(
            f"tare: the latest sample (seq {last.seq}, flags {last.flags}) is not a valid pose; "
            "home the encoders and wait for valid samples, then tare"
        )
    acq.tare = tare_from_pose(pose)
    return {"ok": True, "tared": True, "tare_pose": list(acq.tare.pose), "seq": last.seq}


# ---------------------------------------------------------------- counters
def parse_counters(m: dict[str, Any]) -> bool:
    _only_keys(m, CountersCommand.fields(), CountersCommand.VERB)
    latches = CountersCommand.from_map(m).latches
    latches = True if latches is None and "latches" not in m else latches
    if not isinstance(latches, bool):
        raise CommandError(f"counters: latches must be true or false, got {latches!r}")
    return latches


def counts_state(acq: Acquisition) -> dict[str, Any]:
    last = acq.last
    counts = [int(v) for v in last.counts] if len(last.counts) else None
    off = acq.offsets_counts
    return {
        "seq": last.seq,
        "t_ns": last.t_ns,
        "t_mono_ns": last.t_mono_ns,
        "board_ticks": last.board_ticks,
        "counts": counts,
        "counts_seq": last.counts_seq,
        "index_live": [bool(v) for v in last.index_live] if len(last.index_live) else None,
        "abs_counts": None if counts is None or off is None else [c + int(o) for c, o in zip(counts, off, strict=True)],
        **homing_state(acq),
    }
