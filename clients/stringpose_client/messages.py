"""The stringpose wire contract, v1: Zenoh key expressions, the pose sample, the status message.

This module is the one definition of the wire format. The service imports it; it imports nothing of
the service (only msgpack). Extend, don't break: new fields may be added to a message, existing ones
keep their name, unit and meaning; a decoder ignores fields it does not know.

Units: mm, rad, ns. Frames: a pose is helmet-in-ring (T_base_helmet), Euler angles intrinsic ZYX
``[a_z, a_y, a_x]`` (the paper's roll, pitch, yaw), quaternions ``[w, x, y, z]``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from enum import IntFlag
from typing import Any

import msgpack

WIRE_VERSION = 1
ENCODING = "application/msgpack"


class Flags(IntFlag):
    """Quality flags of a pose sample (bit values are part of the contract)."""

    NONE = 0
    NOT_HOMED = 1
    UNCALIBRATED = 2
    FK_NOT_CONVERGED = 4
    LENGTH_OUT_OF_RANGE = 8
    BOARD_TIMEOUT = 16
    BOARD_ERROR = 32
    LATE = 64
    SEED_RESET = 128
    # v1 extensions (added by the core; old decoders just see extra bits)
    LENGTH_JUMP = 256  # a reading moved faster than a string can (glitch, detached string): invalid
    TARED = 512  # the pose is the displacement since a tare (D = T_now @ inv(T_tare), ring frame), not absolute
    OUT_OF_WORKSPACE = 1024  # FK converged to a pose the helmet cannot reach inside the ring: invalid
    # FK converged next to a singular configuration (sigma_min of the inverse Jacobian below the core's
    # min_jacobian_sigma): length errors are amplified and a second solution may lie close by: invalid
    NEAR_SINGULAR = 2048
    # FK could not establish that this pose is the only solution of the six lengths inside the workspace, nor pick
    # it out by continuity from the last trusted pose (another solution lies within reach): invalid until the
    # ambiguity is resolved. SEED_RESET on a valid sample means the pose came from that search and was resolved.
    AMBIGUOUS = 4096
    # the first readings after a blind gap (no reading for longer than the core's blind_gap_ms, or a board link
    # identified again): a string that came off during the gap reels in smoothly, indistinguishable from helmet
    # motion once its onset is hidden, so the samples are held invalid until the strings' motion rules one out
    # (no string shortening as fast as a reeling spring) or one would have reached its stop: invalid
    AFTER_GAP = 8192
    # redundant strings (a rig of seven or eight; never set on a six-string rig): the lengths of the strings in use
    # disagree by more than quantisation and calibration allow and no single string could be named and left out
    # (seven strings detect a faulty string but cannot name it): invalid until they agree again or re-homing
    INCONSISTENT = 16384
    # one string is left out of the pose (``string_excluded`` says which): it disagreed with the others, who agree
    # without it; the pose is the others' least-squares solution. Not invalidating: the other strings fix the pose
    # with a length to spare. Clears when the string has agreed with the pose again for a few readings, or re-homing
    STRING_EXCLUDED = 32768
    # redundant strings, all in use and consistent, but at this pose a fault of one string too small for the
    # consistency test could move the pose by more than the alert limit (0.5 mm): invalid
    UNPROTECTED = 65536


# Flags that make a sample invalid. LATE and SEED_RESET describe a sample; they do not by themselves
# make a converged, fresh pose wrong. UNCALIBRATED means the designed geometry is in use: the pose is
# a real measurement with the designed-geometry accuracy, so it is flagged but can still be valid.
INVALIDATING_FLAGS = (
    Flags.NOT_HOMED
    | Flags.FK_NOT_CONVERGED
    | Flags.LENGTH_OUT_OF_RANGE
    | Flags.BOARD_TIMEOUT
    | Flags.BOARD_ERROR
    | Flags.LENGTH_JUMP
    | Flags.OUT_OF_WORKSPACE
    | Flags.NEAR_SINGULAR
    | Flags.AMBIGUOUS
    | Flags.AFTER_GAP
    | Flags.INCONSISTENT
    | Flags.UNPROTECTED
)


def flag_names(flags: int) -> list[str]:
    """The names of the flags set in ``flags``, in bit order (``[]`` for none); unknown bits are left out."""
    return [f.name for f in Flags if f.value and flags & f.value and f.name]


class Keys:
    """Zenoh key expressions for one rig id (e.g. ``rig1``)."""

    def __init__(self, rig: str) -> None:
        if not rig or any(c in rig for c in "/*$#?"):
            raise ValueError(f"rig id {rig!r} must be a non-empty name without '/', '*', '$', '#' or '?'")
        self.rig = rig
        root = f"stringpose/{rig}"
        self.root = root
        self.pose = f"{root}/pose"
        self.pose_latest = f"{root}/pose/latest"
        self.pose_history = f"{root}/pose/history"  # queryable: recent samples by seq range (recovery)
        self.status = f"{root}/status"
        self.counts = f"{root}/counts"
        self.alive = f"{root}/alive"
        self.config = f"{root}/config"
        self.sync_in = f"{root}/sync/in"  # edges of the sync-in line (core.sync_in): SyncInEdge, one per edge
        self.sync_out = f"{root}/sync/out"  # the sync-out writes (core.sync_out): SyncOutWrite, one per edge
        # commands answered by the core (queryables; reply is a msgpack map {"ok": bool, ...})
        self.cmd = f"{root}/cmd"
        self.cmd_activate_calibration = f"{root}/cmd/activate_calibration"
        self.cmd_homing = f"{root}/cmd/homing"
        self.cmd_tare = f"{root}/cmd/tare"
        self.cmd_counters = f"{root}/cmd/counters"
        # the emulator's side channels
        self.emulator = f"{root}/emulator"
        self.emulator_truth = f"{root}/emulator/truth"
        self.emulator_cmd = f"{root}/emulator/cmd"


@dataclass(slots=True)
class PoseSample:
    """One tick of the core. ``valid`` is true only when the pose is fresh, homed, converged and in range."""

    seq: int
    t_ns: int
    t_mono_ns: int
    board_ticks: int
    pos_mm: list[float]
    quat_wxyz: list[float]
    euler_zyx_rad: list[float]
    lengths_mm: list[float]
    residual_mm: float
    iterations: int
    valid: bool
    flags: int
    calibration: str
    v: int = WIRE_VERSION
    # a rig of seven or eight strings (fields only sent then; a six-string sample has none of them and decodes with
    # these defaults). lengths_mm keeps the first six strings' readings, so a six-string consumer reads on unchanged
    n_strings: int = 6
    string_lengths_mm: list[float] = field(default_factory=list)  # (n,) every string's homed reading (mm, before dL)
    string_residual_mm: list[float] = field(default_factory=list)  # (n,) measured minus fitted length at the pose
    string_excluded: list[bool] = field(default_factory=list)  # (n,) left out of the pose (STRING_EXCLUDED)
    string_inconsistent: list[bool] = field(default_factory=list)  # (n,) over its tolerance at this reading

    @property
    def flag_set(self) -> Flags:
        return Flags(self.flags)

    @property
    def all_lengths_mm(self) -> list[float]:
        """Every string's homed reading: ``string_lengths_mm`` on a rig of seven or eight, else ``lengths_mm``."""
        return self.string_lengths_mm if self.n_strings > 6 else self.lengths_mm


POSE_FIELDS = (
    "v",
    "seq",
    "t_ns",
    "t_mono_ns",
    "board_ticks",
    "pos_mm",
    "quat_wxyz",
    "euler_zyx_rad",
    "lengths_mm",
    "residual_mm",
    "iterations",
    "valid",
    "flags",
    "calibration",
)

# the fields a sample of a rig with seven or eight strings adds (before ``calibration``, which stays the map's last)
REDUNDANT_FIELDS = (
    "n_strings",
    "string_lengths_mm",
    "string_residual_mm",
    "string_excluded",
    "string_inconsistent",
)
MIN_STRINGS = 6
MAX_STRINGS = 8


def pose_fields(n_strings: int = 6) -> tuple[str, ...]:
    """The keys of a pose sample of a rig of ``n_strings``, in the order the core writes them."""
    if n_strings <= MIN_STRINGS:
        return POSE_FIELDS
    return POSE_FIELDS[:-1] + REDUNDANT_FIELDS + POSE_FIELDS[-1:]


class DecodeError(ValueError):
    """A payload that is not a v1 message of the expected kind."""


def encode_pose(sample: PoseSample) -> bytes:
    return msgpack.packb({k: getattr(sample, k) for k in pose_fields(sample.n_strings)}, use_bin_type=True)


def encode_pose_fields(
    seq: int,
    t_ns: int,
    t_mono_ns: int,
    board_ticks: int,
    pos_mm: list[float],
    quat_wxyz: list[float],
    euler_zyx_rad: list[float],
    lengths_mm: list[float],
    residual_mm: float,
    iterations: int,
    valid: bool,
    flags: int,
    calibration: str,
) -> bytes:
    """Encode a pose sample from its fields without building a PoseSample (the core's hot path)."""
    return msgpack.packb(
        {
            "v": WIRE_VERSION,
            "seq": seq,
            "t_ns": t_ns,
            "t_mono_ns": t_mono_ns,
            "board_ticks": board_ticks,
            "pos_mm": pos_mm,
            "quat_wxyz": quat_wxyz,
            "euler_zyx_rad": euler_zyx_rad,
            "lengths_mm": lengths_mm,
            "residual_mm": residual_mm,
            "iterations": iterations,
            "valid": valid,
            "flags": flags,
            "calibration": calibration,
        },
        use_bin_type=True,
    )


def _unpack_map(payload: bytes | bytearray | memoryview, kind: str) -> dict[str, Any]:
    try:
        m = msgpack.unpackb(bytes(payload), raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several types
        raise DecodeError(f"{kind}: payload is not valid msgpack ({exc})") from None
    if not isinstance(m, dict):
        raise DecodeError(f"{kind}: expected a msgpack map, got {type(m).__name__}")
    v = m.get("v")
    if v != WIRE_VERSION:
        raise DecodeError(f"{kind}: wire version {v!r} is not supported (this client reads v{WIRE_VERSION})")
    return m


def decode_pose(payload: bytes | bytearray | memoryview) -> PoseSample:
    """msgpack bytes -> PoseSample; raises DecodeError on anything that is not a v1 pose sample."""
    m = _unpack_map(payload, "pose sample")
    try:
        s = PoseSample(
            seq=int(m["seq"]),
            t_ns=int(m["t_ns"]),
            t_mono_ns=int(m["t_mono_ns"]),
            board_ticks=int(m["board_ticks"]),
            pos_mm=[float(a) for a in m["pos_mm"]],
            quat_wxyz=[float(a) for a in m["quat_wxyz"]],
            euler_zyx_rad=[float(a) for a in m["euler_zyx_rad"]],
            lengths_mm=[float(a) for a in m["lengths_mm"]],
            residual_mm=float(m["residual_mm"]),
            iterations=int(m["iterations"]),
            valid=bool(m["valid"]),
            flags=int(m["flags"]),
            calibration=str(m["calibration"]),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise DecodeError(f"pose sample: missing or malformed field ({exc!r})") from None
    if len(s.pos_mm) != 3 or len(s.quat_wxyz) != 4 or len(s.euler_zyx_rad) != 3 or len(s.lengths_mm) != 6:
        raise DecodeError("pose sample: pos_mm needs 3, quat_wxyz 4, euler_zyx_rad 3 and lengths_mm 6 values")
    if "n_strings" in m:
        _decode_strings(m, s)
    return s


def _decode_strings(m: dict[str, Any], s: PoseSample) -> None:
    """The fields of a rig of seven or eight strings into ``s`` (DecodeError if malformed)."""
    try:
        n = int(m["n_strings"])
        s.string_lengths_mm = [float(a) for a in m["string_lengths_mm"]]
        s.string_residual_mm = [float(a) for a in m["string_residual_mm"]]
        s.string_excluded = [bool(a) for a in m["string_excluded"]]
        s.string_inconsistent = [bool(a) for a in m["string_inconsistent"]]
    except (KeyError, TypeError, ValueError) as exc:
        raise DecodeError(f"pose sample: missing or malformed per-string field ({exc!r})") from None
    lists = (s.string_lengths_mm, s.string_residual_mm, s.string_excluded, s.string_inconsistent)
    if not MIN_STRINGS < n <= MAX_STRINGS or any(len(v) != n for v in lists):
        raise DecodeError(f"pose sample: n_strings {n} must be 7 or 8 with that many values in each per-string field")
    if s.string_lengths_mm[:6] != s.lengths_mm:
        raise DecodeError("pose sample: lengths_mm must be the first six of string_lengths_mm")
    s.n_strings = n


@dataclass(slots=True)
class SyncInEdge:
    """An edge of the sync-in input (``stringpose/<rig>/sync/in``; the scanner's TTL on a board home input,
    docs/reconstruction.md). The board samples its inputs at each block read, so the edge happened after the
    block read of ``prev_board_ticks`` and at or before that of ``board_ticks`` (the sample ``seq``'s, on the
    samples' ``board_ticks`` scale). ``prev_board_ticks`` is 0 when that interval is not known (a failed read
    came between: the edge is then not usable for timing). ``n`` counts the edges the core saw since it started
    (1, 2, ...): a gap in ``n`` is an edge lost on the way."""

    n: int
    seq: int
    board_ticks: int
    prev_board_ticks: int
    level: bool  # the input's new level (True: rising edge)
    line: int  # the home input (DIGIN bit 0..3)
    v: int = WIRE_VERSION


SYNC_IN_FIELDS = ("v", "n", "seq", "board_ticks", "prev_board_ticks", "level", "line")


def encode_sync_in_edge(edge: SyncInEdge) -> bytes:
    return msgpack.packb({k: getattr(edge, k) for k in SYNC_IN_FIELDS}, use_bin_type=True)


def decode_sync_in_edge(payload: bytes | bytearray | memoryview) -> SyncInEdge:
    """msgpack bytes -> SyncInEdge; DecodeError for anything else."""
    m = _unpack_map(payload, "sync-in edge")
    try:
        e = SyncInEdge(
            n=int(m["n"]),
            seq=int(m["seq"]),
            board_ticks=int(m["board_ticks"]),
            prev_board_ticks=int(m["prev_board_ticks"]),
            level=bool(m["level"]),
            line=int(m["line"]),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise DecodeError(f"sync-in edge: missing or malformed field ({exc!r})") from None
    if e.n < 1 or e.board_ticks <= 0 or not 0 <= e.prev_board_ticks < e.board_ticks or not 0 <= e.line <= 3:
        raise DecodeError(f"sync-in edge: implausible values {e}")
    return e


@dataclass(slots=True)
class SyncOutWrite:
    """A write of the sync-out code to the board output (``stringpose/<rig>/sync/out``, docs/reconstruction.md):
    sent ``delay_ns`` (the core's clock) after the request of the block read of sample ``seq`` (its
    ``board_ticks``): the edge reaches the board about that long after the board latched that block (the way
    to the board is in both). ``n`` counts the writes since the core started (a gap: a record lost on the way,
    or a write after a retried read, which has none)."""

    n: int
    seq: int
    board_ticks: int
    delay_ns: int
    level: bool  # the output's new level (True: rising edge)
    line: int  # the digital output (0..3)
    v: int = WIRE_VERSION


SYNC_OUT_FIELDS = ("v", "n", "seq", "board_ticks", "delay_ns", "level", "line")


def encode_sync_out_write(w: SyncOutWrite) -> bytes:
    return msgpack.packb({k: getattr(w, k) for k in SYNC_OUT_FIELDS}, use_bin_type=True)


def decode_sync_out_write(payload: bytes | bytearray | memoryview) -> SyncOutWrite:
    """msgpack bytes -> SyncOutWrite; DecodeError for anything else."""
    m = _unpack_map(payload, "sync-out write")
    try:
        w = SyncOutWrite(
            n=int(m["n"]),
            seq=int(m["seq"]),
            board_ticks=int(m["board_ticks"]),
            delay_ns=int(m["delay_ns"]),
            level=bool(m["level"]),
            line=int(m["line"]),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise DecodeError(f"sync-out write: missing or malformed field ({exc!r})") from None
    if w.n < 1 or w.board_ticks <= 0 or w.delay_ns < 0 or not 0 <= w.line <= 3:
        raise DecodeError(f"sync-out write: implausible values {w}")
    return w


@dataclass(slots=True)
class Status:
    """Published a few times a second on ``stringpose/<rig>/status``."""

    t_ns: int
    seq: int
    rate_hz: float
    target_rate_hz: float
    lateness_p50_us: float
    lateness_p99_us: float
    lateness_max_us: float
    missed_ticks: int
    late_ticks: int
    board_timeouts: int
    board_errors: int
    fk_failures: int
    valid_fraction: float
    homed: bool
    homing_mode: bool
    calibration: str
    board_link: str  # "ok", "timeout", "error", "connecting"
    board_info: dict[str, Any] = field(default_factory=dict)
    counters: dict[str, int] = field(default_factory=dict)
    v: int = WIRE_VERSION
    # v1 extensions (the core fills them; older cores leave the defaults)
    uncalibrated: bool = False  # the designed geometry is active
    tared: bool = False  # poses are displacements since a tare (flag TARED)
    length_jump_latched: bool = False  # a reading jumped and has not come back (samples flagged LENGTH_JUMP)
    homing_lost_reason: str = ""  # why homing offsets were cleared (board silent/power-cycled), "" if never
    fk_p50_us: float = 0.0  # the tick's compiled call (FK; with the one call also the reply's decode) over the window
    fk_p99_us: float = 0.0
    last_flags: int = 0  # flags of the latest sample
    # the core's tick thread: SCHED_FIFO granted (docs/realtime.md); priority 0 when not; why not / how to grant it
    realtime: bool = False
    realtime_priority: int = 0
    realtime_reason: str = ""


def encode_status(status: Status) -> bytes:
    return msgpack.packb(asdict(status), use_bin_type=True)


def decode_status(payload: bytes | bytearray | memoryview) -> Status:
    m = _unpack_map(payload, "status")
    known = set(Status.__dataclass_fields__)
    try:
        return Status(**{k: m[k] for k in known if k in m})
    except TypeError as exc:
        raise DecodeError(f"status: missing field ({exc})") from None


def encode_map(m: dict[str, Any]) -> bytes:
    """Generic msgpack map with the wire version (commands, replies, counts, emulator truth)."""
    return msgpack.packb({"v": WIRE_VERSION, **m}, use_bin_type=True)


def decode_map(payload: bytes | bytearray | memoryview, kind: str = "message") -> dict[str, Any]:
    return _unpack_map(payload, kind)


# ---------------------------------------------------------------- core commands (queryables cmd/<verb>)
# The control plane builds these, the core parses them (stringpose.core.commands, which also validates the values
# and refuses unknown fields). On the wire each is a msgpack map with the wire version (``encode_map``); a field
# left at None is not sent. ``from_map`` takes the known fields as they came, without checking their types: the
# core's parser says what is wrong with a value.
class _Command:
    """A core command's payload: ``to_map()`` / ``encode()`` to send it, ``from_map()`` / ``decode()`` to read it."""

    VERB = ""

    def to_map(self) -> dict[str, Any]:
        return {k: v for k, v in asdict(self).items() if v is not None}  # type: ignore[call-overload]

    def encode(self) -> bytes:
        return encode_map(self.to_map())

    @classmethod
    def fields(cls) -> set[str]:
        return set(cls.__dataclass_fields__)  # type: ignore[attr-defined]

    @classmethod
    def from_map(cls, m: dict[str, Any]):
        return cls(**{k: m[k] for k in cls.fields() if k in m})

    @classmethod
    def decode(cls, payload: bytes | bytearray | memoryview):
        return cls.from_map(_unpack_map(payload, cls.VERB))


@dataclass(frozen=True)
class ActivateCalibrationCommand(_Command):
    """``cmd/activate_calibration``: run calibration ``id``; ``geometry`` ``{name, legs: [6 x {B_mm, H_mm, dL_mm}]}``
    is left out only for the designed geometry (id ``designed``). A leg may add ``length_scale`` (k_i, the
    paper+scale calibration model: length = k_i * reading + dL_i; absent = 1) and ``guide_radius_mm`` (r_i, the
    exit-guide models: the string's wrap r_i phi_i round its guide; absent = 0, no guide) and, on a rig of seven or
    eight strings, ``length_error_bound_mm`` (c_i, the string's length-error bound measured from its calibration's
    readings, every leg or none, each in (0, 0.5] mm; absent = the core's one configured bound for every string)."""

    VERB = "activate_calibration"
    id: Any = None
    geometry: Any = None


@dataclass(frozen=True)
class HomingCommand(_Command):
    """``cmd/homing``: ``action`` enter | leave | set_offsets | clear; set_offsets carries the six
    ``offsets_counts`` (absolute = board count + offset) and, when homing armed one, the board's ``reset_sentinel``."""

    VERB = "homing"
    action: Any = None
    offsets_counts: Any = None
    reset_sentinel: Any = None

    def to_map(self) -> dict[str, Any]:
        m = super().to_map()
        if "offsets_counts" in m:
            m["offsets_counts"] = list(m["offsets_counts"])
        return m


@dataclass(frozen=True)
class TareCommand(_Command):
    """``cmd/tare``: ``action`` set (the latest valid pose becomes the zero) | clear."""

    VERB = "tare"
    action: Any = None


@dataclass(frozen=True)
class CountersCommand(_Command):
    """``cmd/counters``: the raw counts, loop counters and board facts; ``latches`` false skips the index-latch
    read (default true)."""

    VERB = "counters"
    latches: Any = None
