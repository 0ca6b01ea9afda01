"""The rig's error sources beyond quantization, each with a physical unit, and the named profiles.

A hypothesis of what makes the paper's measured errors (its Tables 3 and 4) larger than an ideal rig's. Each
source is a field of ``RigErrorModel``; zero means absent. The chain they act on:

lengths (what each encoder reads)
    geometric length ||P_i||, P_i = R H_i + t - B_i (true geometry)
    + ``exit_guide_radius_mm`` * phi_i: the string leaves the encoder over a guide (eyelet / pulley) of that
      radius; when the string's direction turns by phi_i (rad) away from its direction at the nominal pose, the
      exit point moves round the guide and the string wraps r * phi_i more (or less) of it. 0 for a point exit.
    - dL_i (the paper's offset)
    then times (1 + ``encoder_scale_error[i]``): encoder i's true counts per mm are (1 + s_i) times the 60 the
    board's reading assumes (a spool whose effective diameter is off; string stretch proportional to the
    extracted length under the spring's rising tension acts the same way and is not told apart from it).

ground truth (what the robot reports, helmet in ring)
    ``tcp_offset_mm`` d (helmet frame): the robot's TCP is not at the helmet centre but at H + d; the
    registration read at the nominal pose (the paper's) makes the report zero there, so the robot reports the
    TCP motion C^-1 X C, C = Trans(d): a rotation R about the helmet centre reads as a translation (R - I) d.
    ``robot_translation_scale_error`` k_t, ``robot_rotation_scale_error`` k_r (fractions): the robot's absolute
    (kinematic) error: its reported displacement from the nominal pose is (1 + k_t) times the true translation
    and (1 + k_r) times the true rotation vector.
    ``robot_rotation_axis_scale_error`` a (3, fractions, summing to 0): the rotation scale differs by axis of the
    ring frame, the rotation vector's component about axis m reported (1 + k_r + a_m) times the true one. Different
    joints turn the tool about different axes (at the nominal configuration chiefly each wrist joint about one), and
    their scale and compliance errors differ; k_r is their mean. Unlike k_r, which a calibration absorbs almost
    wholly into the attachment points (a common scale of the lever arms), the part of a along each string's moment
    arm no rig parameter follows: it stays in the calibrated rotations, growing with the angle.
    ``robot_noise_mm`` / ``robot_noise_deg``: the per-pose random error (RMS magnitudes; the paper's ~0.1 mm).
    ``registration_error_mm`` / ``registration_error_deg`` (3 each, ZYX Euler): the robot-to-ring registration
    taken as known but off by the fixed transform E: the report is E X.

Profiles: ``ideal`` is the twin as it was before this model (quantization and the robot's 0.1 mm / 0.02 deg
noise only); ``paper-budget`` is the set of values fitted to the paper's Tables 3 and 4 by
``bench/fit_paper_budget.py`` (docs/accuracy.md gives the fit and its residuals). Neither is a measurement of a
real rig: ``paper-budget`` is the simplest combination found that reproduces the published numbers.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from ..kinematics.geometry import MAX_LEGS, MIN_LEGS, N_LEGS, Geometry


def _zeros(n: int) -> tuple[float, ...]:
    return (0.0,) * n


@dataclass(frozen=True)
class RigErrorModel:
    """Error sources of the rig (module docstring); every field in the unit its name says, zero = absent."""

    encoder_scale_error: tuple[float, ...] = field(default_factory=lambda: _zeros(N_LEGS))
    exit_guide_radius_mm: float = 0.0
    tcp_offset_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    robot_translation_scale_error: float = 0.0
    robot_rotation_scale_error: float = 0.0
    robot_rotation_axis_scale_error: tuple[float, float, float] = (0.0, 0.0, 0.0)
    robot_noise_mm: float = 0.1
    robot_noise_deg: float = 0.02
    registration_error_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    registration_error_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if not MIN_LEGS <= len(self.encoder_scale_error) <= MAX_LEGS:
            raise ValueError(
                f"encoder_scale_error needs {N_LEGS} values (one per encoder; {MIN_LEGS}..{MAX_LEGS} on a rig with "
                f"redundant strings), got {len(self.encoder_scale_error)}"
            )
        for name in (
            "tcp_offset_mm",
            "registration_error_mm",
            "registration_error_deg",
            "robot_rotation_axis_scale_error",
        ):
            if len(getattr(self, name)) != 3:
                raise ValueError(f"{name} needs 3 values, got {len(getattr(self, name))}")
        values = [
            *self.encoder_scale_error,
            self.exit_guide_radius_mm,
            *self.tcp_offset_mm,
            self.robot_translation_scale_error,
            self.robot_rotation_scale_error,
            *self.robot_rotation_axis_scale_error,
            self.robot_noise_mm,
            self.robot_noise_deg,
            *self.registration_error_mm,
            *self.registration_error_deg,
        ]
        if not all(math.isfinite(float(v)) for v in values):
            raise ValueError("every error source must be a finite number")
        if min(self.exit_guide_radius_mm, self.robot_noise_mm, self.robot_noise_deg) < 0:
            raise ValueError("exit_guide_radius_mm, robot_noise_mm and robot_noise_deg must be >= 0")
        if max(abs(s) for s in self.encoder_scale_error) >= 0.5:
            raise ValueError("an encoder scale error of 50 % or more is not a plausible spool")
        if abs(sum(self.robot_rotation_axis_scale_error)) > 1e-9:
            raise ValueError(
                "robot_rotation_axis_scale_error must sum to 0 (the deviations of each axis from the mean rotation "
                f"scale, robot_rotation_scale_error); got a sum of {sum(self.robot_rotation_axis_scale_error):g}"
            )

    # ---- lengths
    @property
    def has_length_errors(self) -> bool:
        return self.exit_guide_radius_mm > 0 or any(s != 0 for s in self.encoder_scale_error)

    def raw_lengths_mm(self, pose: np.ndarray, geometry: Geometry) -> np.ndarray:
        """(..., 6) true poses -> (..., 6) what the encoders read (mm, before quantization): module docstring."""
        from ..kinematics.rotations import matrix_from_euler_zyx

        x = np.asarray(pose, dtype=float)
        R = matrix_from_euler_zyx(x[..., 3:6])
        P = np.einsum("...ab,ib->...ia", R, geometry.helmet_mm) + x[..., None, 0:3] - geometry.base_mm
        norm = np.linalg.norm(P, axis=-1)
        length = norm
        if self.exit_guide_radius_mm > 0:
            u0 = geometry.helmet_mm - geometry.base_mm
            u0 = u0 / np.linalg.norm(u0, axis=-1, keepdims=True)
            cos_phi = np.clip(np.einsum("...ia,ia->...i", P, u0) / norm, -1.0, 1.0)
            length = norm + self.exit_guide_radius_mm * np.arccos(cos_phi)
        return (length - geometry.dl_mm) * (1.0 + np.asarray(self.encoder_scale_error))

    # ---- ground truth
    @property
    def has_robot_errors(self) -> bool:
        """Any systematic robot-side source (TCP offset, robot scale, registration); the noise is not one."""
        return bool(
            any(self.tcp_offset_mm)
            or self.robot_translation_scale_error
            or self.robot_rotation_scale_error
            or any(self.robot_rotation_axis_scale_error)
            or any(self.registration_error_mm)
            or any(self.registration_error_deg)
        )

    def _motion_reported(self, T: np.ndarray) -> np.ndarray:
        """(..., 4, 4) true helmet transforms -> the TCP motion the robot reports before noise and registration:
        C^-1 X C (TCP offset), then its translation and rotation vector scaled (absolute error)."""
        from ..kinematics.rotations import matrix_from_rotvec, rotvec_from_matrix

        d = np.asarray(self.tcp_offset_mm, dtype=float)
        if d.any():
            C = np.eye(4)
            C[:3, 3] = d
            Cinv = np.eye(4)
            Cinv[:3, 3] = -d
            T = Cinv @ T @ C
        axes = np.asarray(self.robot_rotation_axis_scale_error, dtype=float)
        if self.robot_translation_scale_error or self.robot_rotation_scale_error or axes.any():
            T = T.copy()
            T[..., :3, 3] *= 1.0 + self.robot_translation_scale_error
            rv = rotvec_from_matrix(T[..., :3, :3]) * (1.0 + self.robot_rotation_scale_error + axes)
            T[..., :3, :3] = matrix_from_rotvec(rv)
        return T

    def _registered(self, T: np.ndarray) -> np.ndarray:
        """E T: the report in the ring frame as a misregistration E makes it."""
        from ..kinematics.rotations import matrix_from_euler_zyx

        if not (any(self.registration_error_mm) or any(self.registration_error_deg)):
            return T
        E = np.eye(4)
        E[:3, :3] = matrix_from_euler_zyx(np.radians(np.asarray(self.registration_error_deg, dtype=float)))
        E[:3, 3] = self.registration_error_mm
        return E @ T

    def systematic_reported_poses(self, pose: np.ndarray) -> np.ndarray:
        """(..., 6) true helmet poses -> (..., 6) what the robot reports without its noise (TCP offset, robot
        scale errors, registration): the emulated UR3 adds its own per-target error and jitter to this."""
        from ..kinematics.pose import pose_from_transform, transform_from_pose

        T = transform_from_pose(np.asarray(pose, dtype=float))
        return pose_from_transform(self._registered(self._motion_reported(T)))

    def reported_poses(self, pose: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """(..., 6) true helmet poses -> (..., 6) what the robot reports (module docstring); draws the noise
        from ``rng`` (always the same draws in the same order, whatever the values)."""
        from ..kinematics.pose import pose_from_transform, transform_from_pose
        from ..kinematics.rotations import matrix_from_rotvec

        x = np.asarray(pose, dtype=float)
        T = self._motion_reported(transform_from_pose(x))
        dt = rng.normal(0.0, self.robot_noise_mm / math.sqrt(3.0), x.shape[:-1] + (3,))
        dr = rng.normal(0.0, math.radians(self.robot_noise_deg) / math.sqrt(3.0), x.shape[:-1] + (3,))
        T[..., :3, 3] += dt
        T[..., :3, :3] = np.einsum("...ij,...jk->...ik", matrix_from_rotvec(dr), T[..., :3, :3])
        return pose_from_transform(self._registered(T))

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}

    def replace(self, **changes) -> RigErrorModel:
        return replace(self, **changes)

    def for_strings(self, n: int, seed: int = 0) -> RigErrorModel:
        """The same sources on a rig of ``n`` strings: the encoders given keep their scale errors; each further one
        gets a seeded draw from a normal of their RMS (encoders of the same model, miscalibrated alike)."""
        k = len(self.encoder_scale_error)
        if n <= k:
            return self if n == k else self.replace(encoder_scale_error=tuple(self.encoder_scale_error[:n]))
        given = np.asarray(self.encoder_scale_error, dtype=float)
        rms = float(np.sqrt(np.mean(given**2)))
        more = np.random.default_rng(seed + 4000).normal(0.0, rms, n - k) if rms > 0 else np.zeros(n - k)
        return self.replace(encoder_scale_error=tuple(given.tolist() + np.round(more, 5).tolist()))


IDEAL = RigErrorModel()

# Fitted by bench/fit_paper_budget.py --with-registration --with-rotation-axes --seeds 0,1,2,3,4 (docs/accuracy.md:
# the runs) to the paper's Tables 3 and 4, ours the mean over the experiment's seeds 0-4 of each shell's column (the
# profile stands for the rig's error sources, so it is fitted to what the experiment gives in expectation, not to
# one seed's draws; docs/accuracy.md: the fit over seeds and the seeds' spread), rounded to 3-4 digits (the counts'
# quantization makes the fit's residuals step functions of the values: coarser rounding moves them). A hypothesis, not a
# measurement: the common part of the encoder scale errors (about +3.5 %) and the robot's translation scale error
# trade against each other in the fit (docs/accuracy.md).
PAPER_BUDGET = RigErrorModel(
    encoder_scale_error=(0.03472, -0.00038, 0.05361, 0.03819, 0.05758, 0.02964),
    exit_guide_radius_mm=3.383,
    tcp_offset_mm=(4.912, 3.454, 2.984),
    robot_translation_scale_error=0.07159,
    robot_rotation_scale_error=0.04261,
    robot_rotation_axis_scale_error=(-0.00058, 0.01054, -0.00996),
    robot_noise_mm=0.02334,
    robot_noise_deg=0.02292,
    registration_error_mm=(0.0133, -0.2977, 0.0257),
    registration_error_deg=(0.0395, -0.0513, -0.0025),
)

PROFILES: dict[str, RigErrorModel] = {"ideal": IDEAL, "paper-budget": PAPER_BUDGET}
PROFILE_DESCRIPTIONS = {
    "ideal": "quantization and robot noise (0.1 mm / 0.02 deg) only: the twin before the error model",
    "paper-budget": "the error budget fitted to the paper's Tables 3 and 4 (a hypothesis, docs/accuracy.md)",
}


def error_profile(name: str) -> RigErrorModel:
    """A named profile, or ValueError naming the known ones."""
    try:
        return PROFILES[name]
    except KeyError:
        raise ValueError(f"unknown rig error profile {name!r}; known: {', '.join(sorted(PROFILES))}") from None
