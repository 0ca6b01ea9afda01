"""A pure physical model of a string-encoder rig, shared by the emulator and offline studies.

Chain: true helmet pose -> true geometric leg lengths (true geometry) -> what each encoder's string
actually measures (geometric length minus the string's offset dL_i: the paper's measurement deficit) ->
plus Gaussian length noise -> quantized to whole encoder counts (60 counts/mm) -> relative to the count
the board's counter held at power-up (the board counter starts at 0 wherever the string happened to be).

Index pulses: each encoder gives 3 index pulses, 4000 counts apart, the first at its own absolute
position (``first_index_mm``), recorded before installation. Homing uses them to turn board counts
back into absolute lengths.

The robot's reported pose carries robot-level error (about 0.1 mm, as the paper measured for the UR3).

Further error sources (encoder scale, string exit guide, TCP offset, robot absolute error, registration) are a
``RigErrorModel`` (rig/errors.py, with the named profiles ``ideal`` and ``paper-budget``); without one the rig
has only quantization, the optional length noise and the robot noise given here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..kinematics.geometry import N_LEGS, Geometry
from ..kinematics.ik import lengths_from_pose
from .errors import RigErrorModel


@dataclass(frozen=True)
class EncoderSpec:
    """String encoder facts (MPS-XXXS-200MM-P): resolution, travel, index pulses.

    The index pulse as the encoder's I line gives it (what a stock board shows as the live I bit): high while
    the absolute count is within ``index_halfwidth_counts`` of an index count, i.e. ``2 w + 1`` counts wide
    (5 counts = 0.083 mm by default), symmetric about the index count. Like A and B it is a function of the
    shaft position, so it is high or low for a given count, never both; the index count itself is the pulse's
    centre. (A latching firmware captures the index count, see the emulator's latch extension.)
    """

    counts_per_mm: float = 60.0
    range_mm: float = 200.0
    index_spacing_counts: int = 4000
    n_index: int = 3
    first_index_mm: tuple[float, ...] = (12.0, 13.5, 11.25, 14.0, 12.75, 13.0)
    index_halfwidth_counts: int = 2

    def index_counts_abs(self, n_strings: int | None = None) -> np.ndarray:
        """(n, n_index) absolute counts of every index pulse of the first ``n_strings`` encoders (default: every one
        ``first_index_mm`` gives; it must give one per string)."""
        first_mm = np.asarray(self.first_index_mm, dtype=float)
        if n_strings is not None:
            if first_mm.shape[0] < n_strings:
                raise ValueError(f"first_index_mm gives {first_mm.shape[0]} encoders' first index; the rig has "
                                 f"{n_strings} strings (rig.encoder.first_index_mm)")  # fmt: skip
            first_mm = first_mm[:n_strings]
        first = np.round(first_mm * self.counts_per_mm).astype(np.int64)
        return first[:, None] + self.index_spacing_counts * np.arange(self.n_index, dtype=np.int64)[None, :]

    def index_live_from_abs_counts(self, abs_counts: np.ndarray) -> np.ndarray:
        """(..., 6) absolute counts -> (..., 6) bool: the I line is high (within the half-width of an index)."""
        c = np.asarray(abs_counts, dtype=np.int64)
        d = np.abs(c[..., None] - self.index_counts_abs())  # (..., 6, n_index)
        return (d <= self.index_halfwidth_counts).any(axis=-1)


@dataclass
class RigModel:
    """The rig's truth and imperfections.

    true_geometry: the real attachment points and offsets (e.g. paper Table 2)
    noise_mm:       standard deviation of Gaussian string-length noise, per reading
    robot_error_mm: RMS magnitude of the robot's translation error (per-axis sigma = this / sqrt(3))
    robot_error_rad: RMS magnitude of the robot's rotation error (rotation vector, per-axis sigma / sqrt(3))
    power_on_abs_counts: (6,) absolute count at which each board counter read 0 (set by power_on)
    errors: the error sources (rig/errors.py); None: none but the robot noise above. When given, its
        robot_noise_mm / robot_noise_deg replace robot_error_mm / robot_error_rad.
    """

    true_geometry: Geometry
    encoder: EncoderSpec = field(default_factory=EncoderSpec)
    noise_mm: float = 0.0
    robot_error_mm: float = 0.1
    robot_error_rad: float = math.radians(0.02)
    seed: int = 0
    power_on_abs_counts: np.ndarray = field(default_factory=lambda: np.zeros(N_LEGS, dtype=np.int64))
    errors: RigErrorModel | None = None

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng(self.seed)
        if self.errors is None:
            self.errors = RigErrorModel(
                robot_noise_mm=self.robot_error_mm, robot_noise_deg=math.degrees(self.robot_error_rad)
            )
        else:
            self.robot_error_mm = self.errors.robot_noise_mm
            self.robot_error_rad = math.radians(self.errors.robot_noise_deg)

    # ---- lengths
    def true_raw_lengths_mm(self, pose: np.ndarray) -> np.ndarray:
        """(..., 6) poses -> (..., 6) noiseless absolute encoder readings (mm): geometric length - dL, with the
        error model's length sources (encoder scale, exit guide) when it has any."""
        if self.errors is not None and self.errors.has_length_errors:
            return self.errors.raw_lengths_mm(pose, self.true_geometry)
        return lengths_from_pose(pose, self.true_geometry) - self.true_geometry.dl_mm

    def abs_counts_from_raw_mm(self, raw_mm: np.ndarray, noisy: bool = True) -> np.ndarray:
        """(..., 6) absolute readings (mm) -> (..., 6) absolute encoder counts (int64, quantized, with noise)."""
        raw = np.asarray(raw_mm, dtype=float)
        if noisy and self.noise_mm > 0:
            raw = raw + self.rng.normal(0.0, self.noise_mm, raw.shape)
        return np.floor(raw * self.encoder.counts_per_mm).astype(np.int64)

    def measured_raw_lengths_mm(self, pose: np.ndarray, noisy: bool = True) -> np.ndarray:
        """(..., 6) poses -> (..., 6) readings a perfectly homed system reports (mm), quantized.

        The reading is the count's cell centre: ``(count + 0.5) / counts_per_mm``, unbiased for floor counting.
        """
        counts = self.abs_counts_from_raw_mm(self.true_raw_lengths_mm(pose), noisy)
        return self.lengths_mm_from_abs_counts(counts)

    def lengths_mm_from_abs_counts(self, abs_counts: np.ndarray) -> np.ndarray:
        return (np.asarray(abs_counts, dtype=float) + 0.5) / self.encoder.counts_per_mm

    # ---- board counters
    def power_on(self, pose: np.ndarray) -> None:
        """The board powers up with the helmet at ``pose``: every counter reads 0 there."""
        self.power_on_abs_counts = self.abs_counts_from_raw_mm(self.true_raw_lengths_mm(pose), noisy=False)

    def board_counts_from_abs(self, abs_counts: np.ndarray) -> np.ndarray:
        """(..., 6) absolute counts -> (..., 6) board counter values (relative to power-up, unwrapped)."""
        return np.asarray(abs_counts, dtype=np.int64) - self.power_on_abs_counts

    def true_homing_offsets_counts(self) -> np.ndarray:
        """(6,) what homing should find: absolute count = board count + offset."""
        return self.power_on_abs_counts.copy()

    # ---- ground truth from the robot
    def robot_measured_pose(self, pose: np.ndarray) -> np.ndarray:
        """(..., 6) true poses -> (..., 6) poses as the robot reports them (robot noise and the error model's
        robot-side sources: TCP offset, absolute error, registration)."""
        assert self.errors is not None
        return self.errors.reported_poses(pose, self.rng)
