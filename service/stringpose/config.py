"""The one configuration tree (pydantic, ``extra="forbid"``) and loaders for the files in config/.

Sections: ``rig`` (id, geometry files, encoder facts), ``board`` (where the FPGA board is, channel map),
``zenoh``, ``core``, ``emulator``, ``api``. Every section has defaults that give the single-machine
loopback setup (README.md, "The processes"), so an empty file is a valid configuration.
"""

from __future__ import annotations

import ipaddress
from pathlib import Path
from typing import Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from .kinematics.geometry import MAX_GUIDE_RADIUS_MM, MAX_LEGS, MIN_LEGS, Geometry
from .sync.code import SyncCode

REPO_ROOT = Path(__file__).resolve().parents[2]
CONFIG_DIR = REPO_ROOT / "config"
DESIGNED_GEOMETRY_FILE = CONFIG_DIR / "geometry-designed.yaml"
PUBLISHED_CALIBRATION_FILE = CONFIG_DIR / "geometry-published-calibration.yaml"


class _Model(BaseModel):
    # allow_inf_nan=False: a NaN or infinite number anywhere (geometry, timeouts, limits) is refused by name
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


# ---------------------------------------------------------------- geometry files
class LegFile(_Model):
    B_mm: tuple[float, float, float]
    H_mm: tuple[float, float, float]
    dL_mm: float = 0.0
    # the paper+scale model's k_i (geometric length = k_i * raw + dL_i); absent: exactly 1
    length_scale: float = Field(1.0, gt=0.8, lt=1.2)
    # the exit guide's radius r_i (the guide models of calibration/guide_model.py); absent: 0, no guide
    guide_radius_mm: float = Field(0.0, ge=0.0, le=MAX_GUIDE_RADIUS_MM)
    # the guide's axis as fitted (unit vector, ring frame); absent: the string's nominal direction
    guide_axis: tuple[float, float, float] | None = None
    # seven or eight strings: the string's length-error bound measured from its calibration's readings (mm,
    # kinematics/redundant_bounds.py); absent: not measured (the core applies core.limits' string_noise_mm)
    length_error_bound_mm: float | None = None


class GeometryFile(_Model):
    """A geometry file: paper Table 1 (designed) or Table 2 (a calibration); six legs, or seven or eight on a rig with
    redundant strings (docs/redundant-strings.md)."""

    name: str
    source: str = ""
    legs: list[LegFile] = Field(min_length=MIN_LEGS, max_length=MAX_LEGS)

    def to_geometry(self) -> Geometry:
        legs = self.legs
        return Geometry([leg.B_mm for leg in legs], [leg.H_mm for leg in legs], [leg.dL_mm for leg in legs], self.name,
                        length_scale=[leg.length_scale for leg in legs],
                        guide_radius_mm=[leg.guide_radius_mm for leg in legs], guide_axis_unit=_guide_axes(legs),
                        length_error_bound_mm=_bounds(legs))  # fmt: skip


def _bounds(legs: list[LegFile]) -> list[float] | None:
    """Every leg's measured length-error bound, or None when no leg gives one (some legs only: refused; the range is
    Geometry's to check)."""
    c = [leg.length_error_bound_mm for leg in legs]
    if all(v is None for v in c):
        return None
    if any(v is None for v in c):
        raise ValueError("length_error_bound_mm is given for some legs and not others: give it for every leg or none")
    return c  # type: ignore[return-value]


def _guide_axes(legs: list[LegFile]) -> list | None:
    """Every leg's fitted guide axis, or None when no leg gives one (a leg without one among others: refused)."""
    axes = [leg.guide_axis for leg in legs]
    if all(a is None for a in axes):
        return None
    if any(a is None for a in axes):
        raise ValueError("guide_axis is given for some legs and not others: give it for every leg or for none")
    return [list(a) for a in axes]  # type: ignore[arg-type]


def load_yaml(path: str | Path) -> dict:
    p = Path(path)
    try:
        data = yaml.safe_load(p.read_text())
    except FileNotFoundError:
        raise ValueError(f"config file {p} does not exist") from None
    except (yaml.YAMLError, ValueError, RecursionError) as exc:  # ValueError: not UTF-8, an int of > 4300 digits
        raise ValueError(f"config file {p} is not valid YAML: {exc}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ValueError(f"config file {p} must hold a mapping at the top level, got {type(data).__name__}")
    if _n_values(data, MAX_YAML_VALUES) > MAX_YAML_VALUES:  # YAML aliases can expand a 1 kB file to 10^9 values
        raise ValueError(f"config file {p} holds more than {MAX_YAML_VALUES} values once its YAML aliases are "
                         "expanded; a config file needs far fewer: remove the repeated aliases")
    return data


MAX_YAML_VALUES = 100_000


def _n_values(data: object, limit: int) -> int:
    """Values in a loaded YAML tree, aliases counted each time they are used; stops counting past ``limit``."""
    n, stack = 0, [data]
    while stack and n <= limit:
        x = stack.pop()
        n += 1
        if isinstance(x, dict):
            stack.extend(x.values())
        elif isinstance(x, list):
            stack.extend(x)
    return n


def load_geometry(path: str | Path) -> Geometry:
    """Read and validate a geometry YAML file -> Geometry."""
    return GeometryFile.model_validate(load_yaml(path)).to_geometry()


def designed_geometry() -> Geometry:
    """The paper's Table 1 (dL = 0)."""
    return load_geometry(DESIGNED_GEOMETRY_FILE)


def published_calibration() -> Geometry:
    """The paper's Table 2, values as printed."""
    return load_geometry(PUBLISHED_CALIBRATION_FILE)


# ---------------------------------------------------------------- sections
def _unicast_host(v: str, what: str) -> str:
    """An IP address or host name; broadcast and multicast addresses are refused (unicast only)."""
    if not v or any(c.isspace() for c in v):
        raise ValueError(f"{what} must be an IP address or host name, got {v!r}")
    try:
        ip = ipaddress.ip_address(v)
    except ValueError:
        return v  # a host name, resolved when used (e.g. a compose service name)
    if getattr(ip, "ipv4_mapped", None) is not None:
        ip = ip.ipv4_mapped  # ::ffff:a.b.c.d is the IPv4 address a.b.c.d
    if ip.is_multicast or str(ip) == "255.255.255.255":
        raise ValueError(f"{what} {v} is a broadcast or multicast address; stringpose only talks unicast")
    return v


class EncoderConfig(_Model):
    """Facts of the string encoders (MPS-XXXS-200MM-P): 60 counts/mm, 200 mm, 3 index pulses 4000 counts apart."""

    counts_per_mm: float = 60.0
    range_mm: float = 200.0
    index_spacing_counts: int = 4000
    # Absolute string length (mm) at each encoder's first index pulse, recorded before installation: one per string
    # (six, or seven or eight: as many as board.channels)
    first_index_mm: tuple[float, ...] = Field((12.0, 13.5, 11.25, 14.0, 12.75, 13.0), min_length=MIN_LEGS,
                                              max_length=MAX_LEGS)  # fmt: skip
    # Usable length window for a valid pose (mm, raw reading); outside it LENGTH_OUT_OF_RANGE.
    min_length_mm: float = 2.0
    max_length_mm: float = 198.0

    def to_spec(self):
        """The rig model's EncoderSpec with these values."""
        from .rig.model import EncoderSpec

        return EncoderSpec(
            counts_per_mm=self.counts_per_mm,
            range_mm=self.range_mm,
            index_spacing_counts=self.index_spacing_counts,
            first_index_mm=tuple(self.first_index_mm),
        )


class RigConfig(_Model):
    id: str = "rig1"
    designed_geometry: Path = DESIGNED_GEOMETRY_FILE
    encoder: EncoderConfig = EncoderConfig()

    @field_validator("id")
    @classmethod
    def _rig_id(cls, v: str) -> str:
        if not v or any(c in v for c in "/*$#? "):
            raise ValueError(f"rig id {v!r} must be a non-empty name without '/', '*', '$', '#', '?' or spaces")
        return v


class BoardConfig(_Model):
    """Where the FPGA board is and how the six strings map onto its encoder channels."""

    host: str = "127.0.0.1"
    port: int = Field(1394, ge=1, le=65535)
    node: int = Field(0, ge=0, le=62)
    timeout_ms: float = Field(20.0, gt=0, le=10_000)
    retries: int = Field(1, ge=0, le=10)
    # Board channel (1-based) of each string, in leg order 1..n: six strings, or seven or eight on one DQLA (its
    # eight encoder channels; the number of channels here is the rig's number of strings, and rig.designed_geometry
    # must have as many legs). With two QLA boards, ``nodes`` lists the node of the board of each string.
    channels: tuple[int, ...] = Field((1, 2, 3, 4, 5, 6), min_length=MIN_LEGS, max_length=MAX_LEGS)
    nodes: tuple[int, ...] | None = None
    # Counting direction per string (one per channel): +1 when a longer string counts up.
    directions: tuple[int, ...] = (1, 1, 1, 1, 1, 1)
    # "auto": use the latch extension register if the board has it, else watch the live I bit.
    index_mode: Literal["auto", "latch", "live"] = "auto"
    # Boards at their own addresses (two QLA boards, Ethernet-only): node -> "host" or "host:port".
    addresses: dict[int, str] | None = None
    # NOFORWARD control bit; false only when a hub board must forward requests to other nodes over FireWire.
    noforward: bool = True
    # "full": the host library's whole real-time block; "short": only up to the last mapped ENC_DATA.
    read_mode: Literal["full", "short"] = "full"
    # Reset sentinel: a spare encoder channel of each board (no string on it) holds a random marker written at
    # homing; a board reset clears it, so every real-time block proves the board kept its counters. Turn it off
    # only if every channel is wired (then a read outage longer than core.unverified_outage_unhome_ms unhomes).
    reset_sentinel: bool = True

    @field_validator("host")
    @classmethod
    def _host(cls, v: str) -> str:
        return _unicast_host(v, "board host")

    @model_validator(mode="after")
    def _one_per_string(self) -> BoardConfig:
        n = len(self.channels)
        if len(self.directions) != n or (self.nodes is not None and len(self.nodes) != n):
            raise ValueError(f"board.channels maps {n} strings: board.directions (and board.nodes) need one entry "
                             f"per channel; got directions {list(self.directions)}, nodes {self.nodes}")  # fmt: skip
        return self

    @field_validator("addresses")
    @classmethod
    def _addresses(cls, v: dict[int, str] | None) -> dict[int, str] | None:
        for node, a in (v or {}).items():
            if not 0 <= node <= 62:
                raise ValueError(f"board.addresses node {node} must be 0..62")
            _unicast_host(a.rsplit(":", 1)[0] if a.count(":") == 1 else a, f"board.addresses[{node}]")
        return v


class ZenohConfig(_Model):
    """Zenoh session settings. Multicast scouting is always off."""

    mode: Literal["peer", "client"] = "peer"
    # The core listens here in peer mode; other processes connect to it (or, with a router, all connect).
    listen: list[str] = ["tcp/127.0.0.1:7447"]
    connect: list[str] = []
    config_file: Path | None = None  # a zenoh JSON5 file for TLS / access control; merged under these keys


class SyncOutConfig(_Model):
    """The sync-out code on a board digital output (docs/reconstruction.md): off unless wired to a scanner."""

    enabled: bool = False
    line: int = Field(0, ge=0, le=3)  # the QLA's digital output (bit 0..3 of the address-6 write)
    seed: int = Field(17, ge=0)
    unit_ms: float = Field(5.0, gt=0, le=1000)
    min_units: int = Field(4, ge=1)
    max_units: int = Field(12, ge=2)
    pulse_ms: float = Field(5.0, gt=0)
    start_ms: float = Field(100.0, ge=0)

    def code(self) -> SyncCode:
        return SyncCode(seed=self.seed, unit_ms=self.unit_ms, min_units=self.min_units, max_units=self.max_units,
                        pulse_ms=self.pulse_ms, start_ms=self.start_ms)

    @model_validator(mode="after")
    def _code_is_valid(self) -> SyncOutConfig:
        self.code()  # ValueError for a code that cannot be drawn
        return self


class SyncInConfig(_Model):
    """Sync in (docs/reconstruction.md): the scanner's gate/frame TTL wired to one of the board's home inputs; the
    core publishes its edges (stringpose/<rig>/sync/in). Off unless wired. The home inputs are not used by homing
    (that uses the encoders' index pulses), so any of the four may be chosen; default input 0."""

    enabled: bool = False
    line: int = Field(0, ge=0, le=3)  # the QLA's home input (DIGIN bit 0..3)


class CoreConfig(_Model):
    rate_hz: float = Field(1000.0, gt=0, le=20000)
    publish_counts: bool = False
    status_rate_hz: float = Field(5.0, gt=0, le=100)
    # The tick thread's SCHED_FIFO priority, taken whenever the host permits it (root, CAP_SYS_NICE or an rtprio
    # limit; docs/realtime.md); refused, one log line says why and how to grant it and the status says realtime
    # false. 0 or None: never. 50: above the emulator's board loop (40) and every normal thread; equal to the
    # kernel's threaded interrupt handlers (their default), so it never preempts them; it sleeps between ticks.
    realtime_priority: int | None = Field(50, ge=0, le=99)
    cpu_affinity: list[int] | None = None
    calibration_store: Path = Path("var/calibrations")
    # per-tick plausibility checks (stringpose.core.acquisition.Limits) and the board link policy
    max_length_rate_mm_s: float = Field(1000.0, gt=0)
    max_length_accel_m_s2: float = Field(60.0, gt=0)
    # The workspace: outside it OUT_OF_WORKSPACE; inside it a pose is valid only when it is the one solution of its
    # lengths (or continuity picks it out): a wider box holds another solution for most poses (AMBIGUOUS). The
    # uniqueness search's seeds were sized by measurement for 15 mm / 15 deg (bench/uniqueness_seeds.py): a larger
    # box is refused (there the seeds miss other solutions: a wrong pose could pass as valid); a smaller one scales
    # the same seeds (run the bench for it before relying on it).
    max_translation_mm: float = Field(15.0, ge=5, le=15)
    max_rotation_deg: float = Field(15.0, ge=5, le=15)
    min_jacobian_sigma: float = Field(0.15, ge=0)  # NEAR_SINGULAR below this (see core.acquisition.Limits)
    # the fastest the helmet moves relative to the ring: the continuity rule's reach after a gap
    max_speed_mm_s: float = Field(500.0, gt=0)
    max_angular_speed_deg_s: float = Field(180.0, gt=0)
    # The hold after a blind gap (AFTER_GAP, core.acquisition "The hold after a blind gap"): more than blind_gap_ms
    # without a reading holds the samples at least hold_min_ms, until no string shortens at half reel_speed_mm_s
    # (the slowest a detached string reels in: the encoder's spring; measure it on the rig)
    blind_gap_ms: float = Field(2.5, gt=0, le=100)
    hold_min_ms: float = Field(3.0, ge=2, le=1000)
    reel_speed_mm_s: float = Field(500.0, gt=0)
    # The reel-in test carries across readings (on a starved host the readings come 2-4 ms apart, each gap a blind gap;
    # a hold restarted at every gap would leave few samples valid). A gap of at most hold_carry_ms after a reading that
    # was not held is judged from that reading (0: every blind gap starts a hold after it); a reading after a gap is
    # released only on the trajectory of the readings before it within hold_release_accel_m_s2 (the helmet's own
    # acceleration relative to the ring; a walking head stays well under it, a reading beyond it is held, not lost).
    # Bounded by what the starved-host sweep measured safe (tests/unit/test_core_gap_hold.py: gaps up to 4 ms; at 30
    # m/s^2 and above it found VALID samples of a detached string): larger values are refused
    hold_carry_ms: float = Field(4.5, ge=0, le=4.5)
    hold_release_accel_m_s2: float = Field(10.0, gt=0, le=20)
    outage_unhome_ms: float = Field(1000.0, gt=0)  # a board silent this long may have been power-cycled
    # Homed without an armed reset sentinel (board.reset_sentinel off, or no spare channel): a read outage this
    # long unhomes, because a board power-cycled within it cannot be told from one that kept its counters.
    unverified_outage_unhome_ms: float = Field(20.0, gt=0)
    # stock board (no index latch), homing mode: extra block reads per tick in its slack time, so the live I bit
    # is sampled faster than the tick rate (stringpose.fpga.index_watch); 0: the ticks' reads only
    homing_extra_reads: int = Field(3, ge=0, le=10)
    # published samples the core keeps for subscribers that lost some on the way (pose/history queryable); 0: none
    pose_history_samples: int = Field(10_000, ge=0, le=1_000_000)
    sync_out: SyncOutConfig = SyncOutConfig()  # the clock-sync code on a digital output (docs/reconstruction.md)
    sync_in: SyncInConfig = SyncInConfig()  # the scanner's TTL on a home input (docs/reconstruction.md)

    @model_validator(mode="after")
    def _blind_gap_above_the_period(self) -> CoreConfig:
        period_ms = 1000.0 / self.rate_hz
        if self.blind_gap_ms < 1.5 * period_ms:
            raise ValueError(
                f"core.blind_gap_ms ({self.blind_gap_ms:g}) must be at least 1.5 tick periods ({1.5 * period_ms:g} ms "
                f"at {self.rate_hz:g} Hz): every tick would be a blind gap"
            )
        return self


class ReconstructionConfig(_Model):
    """The hand-off to image reconstruction (``stringpose sync`` / ``stringpose export``)."""

    # the scanner-to-ring registration: ring coordinates (mm) -> scanner (list-mode, gantry) coordinates; a fixed
    # rigid 4x4, row-major (measured once per rig with the scanner's own phantom registration)
    scanner_from_ring: list[list[float]] = Field(
        default_factory=lambda: [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
    )
    frame_max_mm: float = Field(1.0, gt=0, le=50)  # a new motion frame after this much translation
    frame_max_deg: float = Field(1.0, gt=0, le=30)  # or this much rotation
    # or, instead of both: a new frame when the paper's combined eps = d + 100 mm tan(theta) exceeds this (mm)
    frame_max_eps_mm: float | None = Field(None, gt=0, le=100)
    frame_max_gap_ms: float = Field(5.0, gt=0, le=1000)  # a longer hole between samples ends a frame (a gap)
    max_drift_ppm: float = Field(500.0, gt=0, le=10_000)  # sync: a fitted drift beyond this is no match

    @model_validator(mode="after")
    def _rigid(self) -> ReconstructionConfig:
        from .kinematics.pose import check_rigid_transform

        check_rigid_transform(self.scanner_from_ring, "reconstruction.scanner_from_ring")
        return self


class EmulatedScannerConfig(_Model):
    """The emulator's PET scanner (emulator/scanner.py): its own clock, its gating input on a board output, its
    TTL into a board input. Off unless enabled."""

    enabled: bool = False
    offset_s: float = -5.0  # its list-mode time at the board's power-up (negative: its acquisition starts later)
    drift_ppm: float = Field(100.0, ge=-1000, le=1000)
    tag_loss: float = Field(0.02, ge=0, le=1)
    tag_jitter_us: float = Field(20.0, ge=0)
    extra_tag_hz: float = Field(0.0, ge=0)
    gate_output: int = Field(0, ge=0, le=3)  # the board output wired to its gating input (core.sync_out.line)
    ttl_input: int = Field(0, ge=0, le=3)  # the board home input its TTL drives
    tags_file: Path | None = None  # where it writes the gating tags it recorded (t_ms, list-mode ms), as they come
    # where it logs the rising edges of the TTL it drives, on its own clock (t_ms, list-mode ms; sync in), as they
    # pass (the log a real scanner's gating/frame record gives)
    ttl_file: Path | None = None
    seed: int = 1


class EmulatorConfig(_Model):
    host: str = "127.0.0.1"
    port: int = Field(1394, ge=1, le=65535)
    board_id: int = Field(0, ge=0, le=15)
    true_geometry: Path = PUBLISHED_CALIBRATION_FILE
    seed: int = 1
    noise_mm: float = Field(0.005, ge=0)
    motion: Literal["hold", "walk", "replay"] = "hold"
    replay_file: Path | None = None
    # --- added by the emulator (see stringpose.emulator)
    node: int | None = Field(None, ge=0, le=62)  # FireWire node the board answers as (None: = board_id)
    replay_loop: bool = True
    scanner: EmulatedScannerConfig = EmulatedScannerConfig()
    walk: dict[str, float] = {}  # WalkParams overrides (step_hz, bob_mm, sway_mm, ...)
    index_halfwidth_counts: int = Field(2, ge=0, le=100)  # live I level high within this many counts
    # true: the stringpose index-latch extension (0xD latch, 0xE id); false: a stock board (live I bit only)
    index_latch: bool = True
    tick_hz: float = Field(1000.0, ge=10.0, le=10000.0)  # model knots + truth publishing rate
    # pose of the ring (B) frame in the robot base (R) frame, [t_mm(3), euler_zyx_rad(3)]: the fixed T_R_B
    robot_registration_pose: tuple[float, float, float, float, float, float] = (-300.0, 250.0, 150.0,
                                                                                1.5707963267948966, 0.0, 0.0)
    robot_error_mm: float = Field(0.1, ge=0)
    # the rig's systematic error sources (stringpose.rig.errors): "ideal" (none) or "paper-budget" (fitted to the
    # paper's Tables 3 and 4, docs/accuracy.md); the robot's noise stays robot_error_mm whatever the profile
    error_profile: Literal["ideal", "paper-budget"] = "ideal"
    robot_speed_mm_s: float = Field(50.0, gt=0, le=500)
    # (added for the API's tests: a fast emulated UR3) default angular speed and settling time after a move
    robot_speed_deg_s: float = Field(30.0, gt=0, le=180)
    robot_settle_s: float = Field(0.2, ge=0, le=5)
    # The board loop's SCHED_FIFO priority when the host permits it (it stands in for hardware, which a loaded host
    # does not starve; docs/realtime.md); below the core's 50; only that thread (Zenoh's stay normal). 0: never.
    realtime_priority: int | None = Field(40, ge=0, le=99)

    @field_validator("host")
    @classmethod
    def _host(cls, v: str) -> str:
        return _unicast_host(v, "emulator host")


class UrPositionerConfig(_Model):
    """A real UR robot (ur_rtde). nominal_tcp_pose: TCP pose [x, y, z m, rx, ry, rz rotvec] in the robot base frame
    with the helmet at the nominal pose; tcp_offset: set with setTcp (None: as taught on the pendant)."""

    host: str
    nominal_tcp_pose: tuple[float, float, float, float, float, float]
    tcp_offset: tuple[float, float, float, float, float, float] | None = None
    speed_m_s: float = Field(0.02, gt=0, le=0.25)
    acceleration_m_s2: float = Field(0.2, gt=0, le=1.5)
    frequency_hz: float = Field(125.0, gt=0, le=500)
    max_translation_mm: float = Field(15.0, gt=0, le=30)
    max_rotation_deg: float = Field(15.0, gt=0, le=30)


class ApiConfig(_Model):
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=1, le=65535)
    token_env: str = "STRINGPOSE_API_TOKEN"
    token_file: Path | None = None
    max_upload_bytes: int = Field(5_000_000, gt=0)
    # Zenoh endpoints the API (a client) connects to; empty: zenoh.connect, else the core's zenoh.listen.
    zenoh_connect: list[str] = []
    # Ground-truth positioner for plan-driven jobs: the emulator's UR3, a real UR (ur_rtde), or none.
    positioner: Literal["emulated", "ur", "none"] = "emulated"
    ur: UrPositionerConfig | None = None
    # Where the API keeps its own state (saved homing, robot registration, evaluation reports).
    state_dir: Path = Path("var/api")
    homing_timeout_s: float = Field(120.0, gt=0, le=3600)

    @field_validator("host")
    @classmethod
    def _host(cls, v: str) -> str:
        return _unicast_host(v, "api host")

    @model_validator(mode="after")
    def _ur_needs_settings(self) -> ApiConfig:
        if self.positioner == "ur" and self.ur is None:
            raise ValueError("api.positioner 'ur' needs an api.ur section (host, nominal_tcp_pose)")
        return self


class Settings(_Model):
    rig: RigConfig = RigConfig()
    board: BoardConfig = BoardConfig()
    zenoh: ZenohConfig = ZenohConfig()
    core: CoreConfig = CoreConfig()
    emulator: EmulatorConfig = EmulatorConfig()
    api: ApiConfig = ApiConfig()
    reconstruction: ReconstructionConfig = ReconstructionConfig()

    @model_validator(mode="after")
    def _channels_distinct(self) -> Settings:
        n = len(self.board.channels)
        nodes = self.board.nodes or (self.board.node,) * n
        pairs = list(zip(nodes, self.board.channels, strict=True))
        if len(self.rig.encoder.first_index_mm) != n:
            raise ValueError(f"rig.encoder.first_index_mm gives {len(self.rig.encoder.first_index_mm)} encoders' first "
                             f"index; board.channels maps {n} strings: one per string")  # fmt: skip
        if len(set(pairs)) != n:
            raise ValueError(f"board channel map assigns two strings to one (node, channel): {pairs}")
        return self


def load_settings(path: str | Path | None = None) -> Settings:
    """Load the config tree from a YAML file (None: all defaults)."""
    if path is None:
        return Settings()
    return Settings.model_validate(load_yaml(path))
