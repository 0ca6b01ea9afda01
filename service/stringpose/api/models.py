"""Request and response models of the REST API (pydantic; every bad input -> 422 saying what is wrong).

Poses are 6-vectors ``[t_x, t_y, t_z (mm), a_z, a_y, a_x (rad, intrinsic ZYX)]``, helmet in ring frame.
Raw lengths are what the encoders read after homing (mm), before the calibration's dL is added.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal, get_type_hints

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, create_model, field_validator, model_validator

from stringpose_client.messages import Status

from ..calibration.store import RECORD_FIELDS, CalibrationRecord
from ..kinematics.geometry import MAX_LEGS, MIN_LEGS
from .console.frames import LOOP_FIELDS

MIN_DATASET_POSES = 20  # 7 unknowns per leg; the paper used 732 poses
MAX_DATASET_POSES = 100_000
MAX_PLAN_WAYPOINTS = 5_000
# Workspace the positioner may be sent to (ring frame, from nominal): the helmet's clearance is ~15 mm.
MAX_TRANSLATION_MM = 15.0
MAX_ROTATION_DEG = 15.0


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


def _finite_rows(rows: list[list[float]], name: str, width: int) -> np.ndarray:
    a = np.asarray(rows, dtype=float) if rows else np.zeros((0, width))
    if a.ndim != 2 or a.shape[1] != width:
        raise ValueError(f"{name} must be a list of rows of {width} numbers, got shape {a.shape}")
    bad = np.argwhere(~np.isfinite(a))
    if bad.size:
        r, c = bad[0]
        raise ValueError(f"{name}[{r}][{c}] is {a[r, c]} (NaN or infinite); every value must be a finite number")
    return a


def _length_rows(rows: list[list[float]], name: str) -> np.ndarray:
    """(N, n) lengths, one per string: every row as long as the first (n = 6..8, the rows' own validation), else
    ValueError naming the first row that differs."""
    n = len(rows[0]) if rows else MIN_LEGS
    for i, row in enumerate(rows):
        if len(row) != n:
            raise ValueError(
                f"{name} row {i} has {len(row)} lengths but row 0 has {n}; every row has one length per string "
                f"of the rig ({MIN_LEGS} to {MAX_LEGS}), the same in every row"
            )
    return _finite_rows(rows, name, n)


Row6 = Annotated[list[float], Field(min_length=6, max_length=6)]
# one raw length per string: six, or seven or eight on a rig with redundant strings
LengthRow = Annotated[list[float], Field(min_length=MIN_LEGS, max_length=MAX_LEGS)]
# calibration/models.py: the free-attachment models, the fixed-attachment family, and 'select'
CALIBRATION_MODEL_NAMES = (
    "paper",
    "paper+scale",
    "offsets",
    "offsets+tcp",
    "offsets+registration",
    "offsets+scale",
    "offsets+registration+tcp",
    "offsets+tcp+scale",
    "offsets+registration+scale",
    "offsets+registration+tcp+scale",
    "paper+guide",
    "paper+scale+guide",
    "paper+scale+guide+axis",
    "select",
)
CalibrationModelName = Literal[CALIBRATION_MODEL_NAMES]  # type: ignore[valid-type]


MAX_REFERENCE_ROWS = 1000
ReportPair = Annotated[list[Row6], Field(min_length=2, max_length=2)]


class ReferenceMeasurementsSpec(_Strict):
    """The robot's reports during a lab's reference procedures, with what each reference certifies
    (calibration/references.py): they fix the robot's TCP offset (pivot), its registration (seat), its translation
    and rotation scales (length and angle standards); the calibration is then fitted to the poses the robot's
    reports stand for. Every procedure is optional; poses are rows [t_mm, euler_zyx_rad] as in ``poses``."""

    robot_noise_mm: float = Field(gt=0.0, le=5.0, description="the robot's per-pose noise (RMS), weights the fit")
    robot_noise_deg: float = Field(gt=0.0, le=2.0, description="the robot's per-pose rotation noise (RMS)")
    pivot_reports: list[Row6] | None = Field(
        None, max_length=MAX_REFERENCE_ROWS, description="the helmet's centre held in a fixed cup, turned"
    )
    pivot_tolerance_mm: float = Field(0.005, ge=0.0, le=1.0)
    seat_reports: list[Row6] | None = Field(
        None, max_length=MAX_REFERENCE_ROWS, description="the helmet seated in a mount on the ring, repeatedly"
    )
    seat_pose: Row6 | None = Field(None, description="the mount's certified pose in the ring frame")
    seat_tolerance_mm: float = Field(0.01, ge=0.0, le=1.0)
    seat_tolerance_deg: float = Field(0.005, ge=0.0, le=1.0)
    length_reports: list[ReportPair] | None = Field(
        None, max_length=MAX_REFERENCE_ROWS, description="the two ends of each move across a gauge block"
    )
    length_mm: list[float] | None = Field(None, max_length=MAX_REFERENCE_ROWS, description="certified lengths")
    length_tolerance_mm: float = Field(0.001, ge=0.0, le=1.0)
    angle_reports: list[ReportPair] | None = Field(
        None, max_length=MAX_REFERENCE_ROWS, description="the two ends of each turn across an angle gauge"
    )
    angle_deg: list[float] | None = Field(None, max_length=MAX_REFERENCE_ROWS, description="certified angles")
    angle_tolerance_deg: float = Field(0.002, ge=0.0, le=1.0)

    @model_validator(mode="after")
    def _check(self) -> ReferenceMeasurementsSpec:
        m = self.measurements()  # ValueError (a 422) names what is wrong
        if not m.procedures:
            raise ValueError("references: give at least one procedure (pivot, seat, length or angle standard)")
        return self

    def measurements(self):
        """-> calibration.references.ReferenceMeasurements (arrays)."""
        from ..calibration.references import ReferenceMeasurements

        return ReferenceMeasurements(**self.model_dump())


class Dataset(_Strict):
    """A calibration dataset: N poses, each with the raw lengths of the rig's strings read there (six, or seven or
    eight on a rig with redundant strings: as many as the initial geometry has) and the robot's ground truth, and
    optionally the robot's reports during a lab's reference procedures (``references``)."""

    raw_lengths_mm: list[LengthRow] = Field(
        description="(N, n) raw encoder lengths after homing, mm; n = the rig's strings, 6-8 (the same in every row)"
    )
    poses: list[Row6] = Field(description="(N, 6) ground-truth poses [t_mm, euler_zyx_rad], ring frame")
    rig_id: str | None = Field(None, description="rig the data was recorded on (must match this API's rig if given)")
    note: str = Field("", max_length=2000)
    references: ReferenceMeasurementsSpec | None = Field(
        None,
        description="reference procedures that fix the robot's registration, TCP offset and scales (the "
        "calibration's gauge freedoms); the model is then fitted to the poses with the robot's errors taken out",
    )

    @model_validator(mode="after")
    def _check(self) -> Dataset:
        L = _length_rows(self.raw_lengths_mm, "raw_lengths_mm")
        X = _finite_rows(self.poses, "poses", 6)
        if L.shape[0] != X.shape[0]:
            raise ValueError(
                f"raw_lengths_mm has {L.shape[0]} rows but poses has {X.shape[0]}; give one pose per length row"
            )
        n = L.shape[0]
        if n < MIN_DATASET_POSES:
            raise ValueError(
                f"a calibration needs at least {MIN_DATASET_POSES} poses (7 unknowns per leg plus held-out poses); "
                f"got {n}"
            )
        if n > MAX_DATASET_POSES:
            raise ValueError(f"at most {MAX_DATASET_POSES} poses per dataset, got {n}")
        if np.any(L <= 0) or np.any(L > 1000):
            i = int(np.argwhere((L <= 0) | (L > 1000))[0][0])
            raise ValueError(f"raw_lengths_mm row {i} = {L[i].tolist()} is outside (0, 1000] mm; are these mm?")
        if np.any(np.abs(X[:, 0:3]) > 200):
            i = int(np.argwhere(np.abs(X[:, 0:3]) > 200)[0][0])
            raise ValueError(f"poses row {i} translation {X[i, 0:3].tolist()} mm is implausibly far from nominal")
        if np.any(np.abs(X[:, 3:6]) > math.pi / 2):
            i = int(np.argwhere(np.abs(X[:, 3:6]) > math.pi / 2)[0][0])
            raise ValueError(f"poses row {i} angles {X[i, 3:6].tolist()} exceed pi/2 rad; angles must be in radians")
        return self

    @property
    def n_strings(self) -> int:
        """The strings the dataset has a length of (its rows' width: 6, 7 or 8)."""
        return len(self.raw_lengths_mm[0]) if self.raw_lengths_mm else MIN_LEGS

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(self.raw_lengths_mm, dtype=float), np.asarray(self.poses, dtype=float)

    def canonical(self) -> dict[str, Any]:
        d: dict[str, Any] = {"raw_lengths_mm": self.raw_lengths_mm, "poses": self.poses}
        if self.references is not None:  # absent: the dataset (and its digest) as before
            d["references"] = self.references.model_dump(exclude_none=True)
        return d


def _check_workspace_rows(rows: list[list[float]], name: str) -> None:
    X = _finite_rows(rows, name, 6)
    t = np.linalg.norm(X[:, 0:3], axis=1)
    a = np.degrees(np.max(np.abs(X[:, 3:6]), axis=1)) if len(X) else np.zeros(0)
    for i in range(len(X)):
        if t[i] > MAX_TRANSLATION_MM or a[i] > MAX_ROTATION_DEG:
            raise ValueError(
                f"{name}[{i}] = {X[i].tolist()} is {t[i]:.2f} mm / {a[i]:.2f} deg from nominal; the positioner may go "
                f"at most {MAX_TRANSLATION_MM:g} mm / {MAX_ROTATION_DEG:g} deg (helmet clearance)"
            )


class Acquisition(_Strict):
    """How each pose is measured through the positioner."""

    samples: int = Field(20, ge=1, le=2000, description="pose samples averaged per waypoint (1 kHz stream)")
    settle_s: float = Field(0.05, ge=0.0, le=30.0, description="wait after the robot reports settled, s")
    speed_mm_s: float | None = Field(None, gt=0.0, le=250.0, description="robot speed (positioner default if unset)")
    sample_timeout_s: float = Field(5.0, gt=0.0, le=120.0, description="give up a waypoint after this long")


class PlanSpec(_Strict):
    """A calibration plan: the paper's (a lattice in a sphere, repeated with random rotations), one chosen for
    observability (``optimal``: greedy selection of ``n_poses`` from the lattice with rotations of
    ``optimal_rotation_deg``, stringpose.calibration.optimal_plan) or explicit waypoints."""

    kind: Literal["paper", "optimal", "waypoints"] = "paper"
    n_poses: int = Field(150, ge=24, le=1000, description="poses of an 'optimal' plan")
    optimal_model: Literal["paper", "paper+scale"] = Field(
        "paper", description="the calibration model an 'optimal' plan is chosen for"
    )
    optimal_rotation_deg: float = Field(10.0, gt=0.0, le=15.0, description="rotation of an 'optimal' plan's candidates")
    radius_mm: float = Field(15.0, gt=0.0, le=MAX_TRANSLATION_MM)
    spacing_mm: float = Field(5.0, gt=0.5, le=MAX_TRANSLATION_MM)
    rotation_sets: int = Field(5, ge=0, le=20, description="repeats of the lattice, each with random rotations")
    rotation_sigma_deg: float = Field(3.0, ge=0.0, le=5.0)
    rotation_per: Literal["pass", "pose"] = Field("pass", description="draw rotations once per pass or per pose")
    seed: int = Field(0, ge=0, le=2**31 - 1)
    waypoints: list[Row6] | None = Field(None, description="(N, 6) ring-frame poses, for kind = 'waypoints'")
    acquisition: Acquisition = Acquisition()

    @model_validator(mode="after")
    def _check(self) -> PlanSpec:
        if self.kind == "waypoints":
            if not self.waypoints:
                raise ValueError("plan kind 'waypoints' needs a non-empty 'waypoints' list of 6-vectors")
            if len(self.waypoints) < MIN_DATASET_POSES:
                raise ValueError(f"a plan needs at least {MIN_DATASET_POSES} waypoints, got {len(self.waypoints)}")
            if len(self.waypoints) > MAX_PLAN_WAYPOINTS:
                raise ValueError(f"at most {MAX_PLAN_WAYPOINTS} waypoints, got {len(self.waypoints)}")
            _check_workspace_rows(self.waypoints, "waypoints")
        elif self.waypoints is not None:
            raise ValueError("'waypoints' is only for plan kind 'waypoints'")
        return self


class CalibrationRequest(_Strict):
    """Exactly one of ``plan`` (measure through the positioner) or ``dataset`` (solve offline)."""

    plan: PlanSpec | None = None
    dataset: Dataset | None = None
    initial: str = Field("designed", description="calibration id whose geometry seeds the solve")
    holdout_every: int = Field(5, ge=2, le=100, description="every k-th pose is held out for validation")
    model: CalibrationModelName = Field(
        "paper",
        description="calibration model: 'paper' (7 parameters per leg), 'paper+scale' (+ a length scale per leg), "
        "'offsets[+registration][+tcp][+scale]' (the attachment points held at the initial calibration's; fits the "
        "robot's registration (6), its TCP offset (3), the offsets dL_i and the scales; needs an initial "
        "calibration, not 'designed'), 'paper+guide' / 'paper+scale+guide' (+ the radius of each string's exit "
        "guide; '+axis': and the guide's axis), or 'select': fit every model that applies and keep the one the "
        "held-out poses support",
    )
    activate: bool = Field(False, description="activate the result when the job succeeds")
    note: str = Field("", max_length=2000)

    @model_validator(mode="after")
    def _one(self) -> CalibrationRequest:
        if (self.plan is None) == (self.dataset is None):
            raise ValueError("give exactly one of 'plan' (measure through the positioner) or 'dataset' (solve offline)")
        return self


class HomingRequest(_Strict):
    timeout_s: float = Field(120.0, gt=0.0, le=3600.0, description="give up after this long")
    gesture: bool = Field(True, description="on the emulated rig, let the robot perform the homing gesture")


class EvaluationRequest(_Strict):
    """The paper's accuracy test: shells of radius 1..10 (mm, then deg), 14 points each, 140 + 140 poses."""

    calibration_id: str | None = Field(None, description="calibration to evaluate (default: the active one)")
    shells: list[Annotated[int, Field(ge=1, le=10)]] = Field(
        default_factory=lambda: list(range(1, 11)), min_length=1, max_length=10
    )
    motions: list[Literal["translation", "rotation"]] = Field(
        default_factory=lambda: ["translation", "rotation"], min_length=1, max_length=2
    )
    acquisition: Acquisition = Acquisition()
    compare_calibration_ids: list[Annotated[str, Field(max_length=96)]] = Field(
        default_factory=list,
        max_length=6,
        description="other calibrations to solve the same recordings with, side by side in the report (offline: no "
        "extra robot time); the models the evaluated calibration's job fitted next to it are always included",
    )

    @field_validator("shells")
    @classmethod
    def _distinct(cls, v: list[int]) -> list[int]:
        if len(set(v)) != len(v):
            raise ValueError(f"shells must be distinct, got {v}")
        return sorted(v)


class ErrorBody(BaseModel):
    error: str
    code: str
    detail: dict[str, Any] = {}


class JobRef(BaseModel):
    id: str
    kind: str
    state: str
    href: str


class ActivateResponse(BaseModel):
    id: str
    previous: str | None
    activated_at: str
    core_reply: dict[str, Any] = {}


# ---------------------------------------------------------------- workspace analysis (kinematics/workspace.py)
class RangeStats(BaseModel):
    """Over the poses concerned; None when there are none."""

    min: float | None
    median: float | None
    p95: float | None
    max: float | None


class WorkspaceGeometryRef(BaseModel):
    name: str
    digest: str = Field(description="Geometry.digest(): a content hash of B, H and dL")


class WorkspaceBounds(BaseModel):
    max_translation_mm: float = Field(description="|t| <= this (a ball)")
    max_rotation_deg: float = Field(description="every Euler angle |a_i| <= this")
    min_jacobian_sigma: float = Field(description="NEAR_SINGULAR below this sigma_min of the inverse Jacobian")
    search_margin_mm: float = Field(description="a competing solution this far outside the workspace still counts")
    search_margin_deg: float
    counts_per_mm: float
    shape: str


class SeedSetInfo(BaseModel):
    name: Literal["core", "dense"]
    n_seeds: int
    description: str
    beyond_validated_workspace: bool = Field(description="the workspace exceeds what the core's seeds were sized for")


class MonteCarlo(BaseModel):
    poses: int
    seed: int


class RegionCounts(BaseModel):
    valid: int
    ambiguous: int
    singular: int


class RegionFractions(BaseModel):
    valid: float
    ambiguous: float
    singular: float


class SensitivityStats(BaseModel):
    translation_mm_per_count: RangeStats
    rotation_deg_per_count: RangeStats
    sigma_min: RangeStats


class Sensitivity(BaseModel):
    definition: str
    all: SensitivityStats = Field(description="over every sampled pose")
    valid: SensitivityStats = Field(description="over the valid ones")


class EpsQStats(BaseModel):
    all: RangeStats
    valid: RangeStats


class Quantization(BaseModel):
    definition: str
    threshold_mm: float
    eps_q_mm: EpsQStats
    fraction_below: float = Field(description="fraction of the workspace where eps_q < threshold_mm")
    fraction_valid_and_below: float


class SliceAxis(BaseModel):
    label: str
    values: list[float]


Grid = list[list[float | None]]


class WorkspaceSlice(BaseModel):
    """A plane of the workspace, n x n cells; row k lies at y.values[k], column j at x.values[j]."""

    name: str
    fixed: str = Field(description="the coordinates held at zero")
    x: SliceAxis
    y: SliceAxis
    region: list[list[int]] = Field(description="0 valid, 1 ambiguous, 2 singular, 3 outside (see regions)")
    fractions: RegionFractions = Field(description="of the cells inside the workspace")
    sigma_min: Grid
    translation_mm_per_count: Grid
    rotation_deg_per_count: Grid
    eps_q_mm: Grid


class WorkspaceTiming(BaseModel):
    poses: float
    slices: float
    total: float


class WorkspaceReport(BaseModel):
    """``GET /api/v1/workspace``: where the core can trust a pose of this calibration's geometry."""

    calibration_id: str
    geometry: WorkspaceGeometryRef
    workspace: WorkspaceBounds
    seed_set: SeedSetInfo
    monte_carlo: MonteCarlo
    counts: RegionCounts
    fractions: RegionFractions
    sensitivity: Sensitivity
    quantization: Quantization
    regions: list[str] = Field(description="region names by code")
    warnings: list[str]
    slices: list[WorkspaceSlice] | None = Field(None, description="with ?slices=true")
    slice_grid: int | None = None
    timing_s: WorkspaceTiming = Field(description="of the computation (a cached report keeps its own)")
    cached: bool = Field(False, description="served from the cache (same geometry, workspace and query)")


# ---------------------------------------------------------------- responses of the other routes
# Each names the fields every response has; ``extra="allow"`` keeps whatever else the service adds (reports carry
# nested sections whose shape belongs to calibration/ and evaluation.py), so a response model never drops a field.
class _Open(BaseModel):
    model_config = ConfigDict(extra="allow")


def _fields_of(source: type, names: tuple[str, ...], aliased: dict[str, str] | None = None) -> dict[str, Any]:
    """Required pydantic fields for ``names`` of the dataclass ``source``, typed as it types them: a response model
    derived from the one definition instead of written again. ``aliased``: field -> attribute name for a field whose
    name a BaseModel reserves (``schema``), kept on the wire under its own name."""
    hints, aliased = get_type_hints(source), aliased or {}
    return {aliased.get(n, n): (hints[n], Field(alias=n) if n in aliased else ...) for n in names}


class Health(BaseModel):
    """``GET /healthz``: the process is up."""

    ok: bool
    uptime_s: float | None = Field(description="since the app started; None before the lifespan ran")


class CoreLiveness(_Open):
    alive: bool
    epoch: int = Field(description="times the core's liveliness token appeared")
    liveliness_key: str
    status_age_s: float | None
    endpoints: list[str]
    zenoh_connected: bool
    zenoh_error: str | None


# the loop's fields of the core's status message (stringpose_client.messages.Status), typed as the wire types them
LoopStats = create_model("LoopStats", __base__=_Open, __module__=__name__, **_fields_of(Status, LOOP_FIELDS))


class SavedHoming(_Open):
    """A completed homing as saved by the API (``homing.HomingState``)."""

    offsets_counts: list[int]
    homed_ns: int
    board: dict[str, Any]
    latch_counter: list[int] | None
    latched_counts: list[int] | None
    job_id: str
    reset_sentinel: int | None


class CalibrationState(_Open):
    core: str | None = Field(description="the calibration the core runs")
    store_active: str | None = Field(description="the store's active pointer (or why it is unreadable)")


class LastSample(_Open):
    age_s: float | None
    seq: int
    valid: bool
    flags: int
    flag_names: list[str]
    calibration: str
    wall_clock_age_s: float


class RunningJob(_Open):
    id: str
    kind: str
    state: str


class PositionerState(_Open):
    kind: str
    error: str | None


class StatusReport(_Open):
    """``GET /api/v1/status``; ``core_status`` (the core's whole status message) is added once one came."""

    rig_id: str
    t_ns: int
    core: CoreLiveness
    board_link: str | None
    board_info: dict[str, Any] | None
    loop: LoopStats | None
    homed: bool | None
    homing_mode: bool | None
    saved_homing: SavedHoming | None
    calibration: CalibrationState
    last_sample: LastSample | None
    samples_received: int
    job: RunningJob | None
    positioner: PositionerState
    resync: dict[str, Any] | None = Field(description="the latest resync after a core (re)start")


class CoreHoming(BaseModel):
    homed: bool
    homing_mode: bool


class HomingInfo(BaseModel):
    """``GET /api/v1/homing``."""

    saved: SavedHoming | None
    core: CoreHoming | None


# a stored calibration record as the store writes it (calibration.store: RECORD_FIELDS, then record_sha256)
CalibrationSummary = create_model(
    "CalibrationSummary",
    __base__=_Open,
    __module__=__name__,
    __doc__="A stored calibration record (``calibration.store.CalibrationRecord``); the list leaves its report out.",
    **_fields_of(
        CalibrationRecord,
        tuple(f for f in RECORD_FIELDS if f != "report") + ("record_sha256",),
        aliased={"schema": "schema_"},
    ),
)
CalibrationRecordOut = create_model(
    "CalibrationRecordOut",
    __base__=CalibrationSummary,
    __module__=__name__,
    **_fields_of(CalibrationRecord, ("report",)),
)


class CalibrationList(BaseModel):
    """``GET /api/v1/calibrations``."""

    active: str | None
    calibrations: list[CalibrationSummary]
    problems: list[str] = Field(description="unreadable record files, each with what is wrong")


class ActivePointer(_Open):
    id: str
    activated_at: str
    activated_ns: int
    history: list[dict[str, Any]]


class ActiveCalibration(BaseModel):
    """``GET /api/v1/calibrations/active``."""

    pointer: ActivePointer
    calibration: CalibrationRecordOut


class StoredDataset(_Open):
    """The dataset a calibration was solved from, as stored (a plan's also has its commanded poses, spreads and
    registration)."""

    raw_lengths_mm: list[list[float]]
    poses: list[list[float]]


class EvaluationList(BaseModel):
    evaluations: list[str]


class EvaluationReport(_Open):
    """A stored evaluation report (``evaluation.evaluation_report`` plus what the job adds)."""

    id: str
    rig_id: str
    calibration_id: str
    created_ns: int
    registration: dict[str, Any]
    acquisition: dict[str, Any]
    summary: dict[str, Any]


class JobProgress(BaseModel):
    step: int
    total: int
    fraction: float
    message: str
    eta_s: float | None
    detail: dict[str, Any]


class JobInfo(BaseModel):
    """A job: its state, progress, and once done its result or error (the list leaves results out)."""

    id: str
    kind: str
    rig_id: str
    state: str
    params: dict[str, Any]
    created_ns: int
    started_ns: int | None
    finished_ns: int | None
    progress: JobProgress
    error: str | None
    result: dict[str, Any] | None


class JobList(BaseModel):
    jobs: list[JobInfo]


class CancelResponse(BaseModel):
    id: str
    state: str
    cancel_requested: bool


# ---------------------------------------------------------------- the operator console
class ConsoleSettings(BaseModel):
    """What the operator console (``/console/``) needs to know before it opens its stream."""

    rig_id: str
    token_configured: bool = Field(description="false: this API refuses every change (no token configured)")
    stream_rate_hz: float = Field(description="the stream's default frame rate")
    max_stream_rate_hz: float
    stale_after_s: float = Field(description="a pose older than this is shown as stale, never as current")
    min_length_mm: float = Field(description="the encoders' usable window (raw homed readings)")
    max_length_mm: float


class ConsoleLogin(BaseModel):
    ok: bool
    rig_id: str
