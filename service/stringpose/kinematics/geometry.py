"""Stewart-platform geometry of the string-encoder rig.

A geometry is six legs -- or seven or eight on a rig with redundant strings (MIN_LEGS..MAX_LEGS; a DQLA has eight
encoder channels; kinematics/redundant.py solves the over-determined pose).
Leg i joins base point ``B_i`` (ring frame, mm) to helmet point ``H_i``
(helmet frame, mm); ``dL_i`` (mm) is the string length offset of the paper's calibration:
the geometric leg length is ``raw reading + dL_i`` (paper eq. for f_i: L_i + dL_i - ||X*H_i - B_i||).
A calibration of the model ``paper+scale`` (calibration/models.py) adds a length scale ``k_i`` per leg: the
geometric length is then ``k_i * raw reading + dL_i``; without one every k_i is exactly 1 and nothing changes
(not in the lengths, the dict, nor the digest).
An **exit guide** (``guide_radius_mm``, r_i >= 0 per leg; calibration/guide_model.py) is the string's wrap round a
guide of radius r_i at its exit: the reading then covers ||P_i|| + r_i phi_i, phi_i the angle between the string
P_i = R H_i + t - B_i and the guide's axis a_i, the string's direction at the nominal pose ((H_i - B_i) /
||H_i - B_i||, ``guide_axis``). FK takes it through ``fk_base`` (B_i packed with r_i and a_i, kinematics/fk.py);
without one (None, or every r_i 0) ``fk_base`` is ``base_mm`` itself and FK runs exactly the old arithmetic. The
core's tick applies it too (core/kernel.py ``calibration_pack``), a stored calibration carries r_i per leg
(``guide_radius_mm``, absent = 0).

This module only holds and checks arrays; reading YAML files is done by ``stringpose.config``.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

N_LEGS = 6  # the six strings of a Stewart platform: the least that fix a pose, and the rig's default
MIN_LEGS = 6
MAX_LEGS = 8  # a DQLA board's encoder channels
MAX_LENGTH_SCALE_ERROR = 0.2  # |k_i - 1| accepted in a geometry
MAX_GUIDE_RADIUS_MM = 20.0  # an exit guide's radius accepted in a geometry
# a string's measured length-error bound accepted in a geometry (kinematics/redundant_bounds.py): above the 0.5 mm a
# VALID pose promises, the strings could no longer check each other to that accuracy
MAX_LENGTH_ERROR_BOUND_MM = 0.5


def _checked_guide_axis(axis: np.ndarray | None, radius_mm: np.ndarray) -> np.ndarray | None:
    """The guides' fitted axes as a read-only (n, 3) array of unit vectors (None stays None); ValueError otherwise."""
    if axis is None:
        return None
    n = radius_mm.shape[0]
    ax = np.array(axis, dtype=float)
    if ax.shape != (n, 3) or not np.all(np.isfinite(ax)) or not np.any(radius_mm > 0):
        raise ValueError(f"geometry guide_axis_unit needs ({n}, 3) finite values and a guide, got {ax.shape}")
    norms = np.linalg.norm(ax, axis=1)
    if np.abs(norms - 1.0).max() > 1e-6:
        raise ValueError(f"geometry guide_axis_unit must hold unit vectors, their norms are {norms.tolist()}")
    ax = ax / norms[:, None]
    ax.setflags(write=False)
    return ax


def _checked_bounds(bounds: np.ndarray | None, n: int) -> np.ndarray | None:
    """Each string's length-error bound as a read-only (n,) array (None stays None); ValueError otherwise."""
    if bounds is None:
        return None
    c = np.array(bounds, dtype=float)
    if n <= N_LEGS:
        raise ValueError(
            "geometry length_error_bound_mm is for a rig of more than six strings (the lengths check each other only "
            f"then); this geometry has {n}"
        )
    if c.shape != (n,) or not np.all(np.isfinite(c)) or c.min() <= 0 or c.max() > MAX_LENGTH_ERROR_BOUND_MM:
        raise ValueError(
            f"geometry length_error_bound_mm needs {n} finite values in (0, {MAX_LENGTH_ERROR_BOUND_MM:g}] mm, got "
            f"{c.tolist()}"
        )
    c.setflags(write=False)
    return c


@dataclass(frozen=True)
class Geometry:
    """Attachment points and length offsets.

    base_mm:   (n, 3) B_i in the ring (base) frame, mm (n = 6 strings, or 7 or 8 with redundant ones)
    helmet_mm: (n, 3) H_i in the helmet frame, mm
    dl_mm:     (n,)   string length offsets dL_i, mm
    name:      a label (e.g. ``designed``, ``published-calibration`` or a calibration id)
    length_scale: (n,) k_i, dimensionless (None: all exactly 1); each within MAX_LENGTH_SCALE_ERROR of 1
    """

    base_mm: np.ndarray
    helmet_mm: np.ndarray
    dl_mm: np.ndarray
    name: str = "unnamed"
    length_scale: np.ndarray | None = None
    # (n,) r_i of the exit guides, mm, 0 <= r_i <= MAX_GUIDE_RADIUS_MM (None: no guide, all 0; module docstring)
    guide_radius_mm: np.ndarray | None = None
    # (n, 3) the guides' axes a_i as fitted (calibration/guide_model.py ``+axis``; unit vectors); None: each
    # string's nominal direction (H_i - B_i) / ||H_i - B_i||. Only with a guide.
    guide_axis_unit: np.ndarray | None = None
    # (n,) c_i, each string's calibration and noise bound (mm) measured from the calibration's own readings
    # (kinematics/redundant_bounds.py), the consistency test's per-string bound in the core; seven or eight strings
    # only, each in (0, MAX_LENGTH_ERROR_BOUND_MM]. None: not measured (the core applies Limits.string_noise_mm).
    length_error_bound_mm: np.ndarray | None = None

    def __post_init__(self) -> None:
        b = np.array(self.base_mm, dtype=float)
        h = np.array(self.helmet_mm, dtype=float)
        d = np.array(self.dl_mm, dtype=float)
        n = b.shape[0] if b.ndim == 2 else -1
        if not MIN_LEGS <= n <= MAX_LEGS or b.shape != (n, 3) or h.shape != (n, 3) or d.shape != (n,):
            raise ValueError(
                f"geometry needs base_mm (n, 3), helmet_mm (n, 3), dl_mm (n,) for n = {MIN_LEGS}..{MAX_LEGS} "
                f"strings; got {b.shape}, {h.shape}, {d.shape}"
            )
        for label, a in (("base_mm", b), ("helmet_mm", h), ("dl_mm", d)):
            if not np.all(np.isfinite(a)):
                raise ValueError(f"geometry {label} holds a non-finite value: {a.tolist()}")
        k = np.ones(n) if self.length_scale is None else np.array(self.length_scale, dtype=float)
        if k.shape != (n,) or not np.all(np.isfinite(k)):
            raise ValueError(f"geometry length_scale needs {n} finite values, got {k.tolist()}")
        if np.abs(k - 1.0).max() > MAX_LENGTH_SCALE_ERROR:
            raise ValueError(
                f"geometry length_scale {k.tolist()} is more than {MAX_LENGTH_SCALE_ERROR:g} away from 1: no "
                "plausible encoder is that far off its counts per mm"
            )
        n_legs = b.shape[0]
        g = np.zeros(n_legs) if self.guide_radius_mm is None else np.array(self.guide_radius_mm, dtype=float)
        if g.shape != (n_legs,) or not np.all(np.isfinite(g)) or g.min() < 0 or g.max() > MAX_GUIDE_RADIUS_MM:
            raise ValueError(
                f"geometry guide_radius_mm needs {n_legs} finite values in 0 .. {MAX_GUIDE_RADIUS_MM:g} mm, got "
                f"{g.tolist()}"
            )
        if np.any(g > 0) and np.any(np.linalg.norm(h - b, axis=1) <= 0):
            raise ValueError("an exit guide needs each string's nominal direction: some H_i equals its B_i")
        object.__setattr__(self, "guide_axis_unit", _checked_guide_axis(self.guide_axis_unit, g))
        object.__setattr__(self, "length_error_bound_mm", _checked_bounds(self.length_error_bound_mm, n_legs))
        for a in (b, h, d, k, g):
            a.setflags(write=False)
        object.__setattr__(self, "guide_radius_mm", g)
        object.__setattr__(self, "length_scale", k)
        object.__setattr__(self, "base_mm", b)
        object.__setattr__(self, "helmet_mm", h)
        object.__setattr__(self, "dl_mm", d)

    @classmethod
    def from_params(cls, params: np.ndarray, name: str = "unnamed", length_scale: np.ndarray | None = None) -> Geometry:
        """(n, 7) per-leg parameter rows [Bx, By, Bz, Hx, Hy, Hz, dL] (and optionally (n,) k_i) -> Geometry."""
        p = np.asarray(params, dtype=float)
        if p.ndim != 2 or not MIN_LEGS <= p.shape[0] <= MAX_LEGS or p.shape[1] != 7:
            raise ValueError(f"per-leg parameters must have shape (n, 7), n = {MIN_LEGS}..{MAX_LEGS}, got {p.shape}")
        return cls(p[:, 0:3], p[:, 3:6], p[:, 6], name=name, length_scale=length_scale)

    @property
    def n_legs(self) -> int:
        """The number of strings (6; 7 or 8 with redundant ones)."""
        return int(self.base_mm.shape[0])

    @property
    def redundant(self) -> bool:
        """More strings than the pose's six degrees of freedom."""
        return self.n_legs > N_LEGS

    def subset(self, legs, name: str | None = None) -> Geometry:
        """The geometry of the strings ``legs`` (indices, in that order), e.g. the first six of an eight-string rig."""
        idx = np.asarray(list(legs), dtype=int)
        k = None if not self.has_length_scale else self.length_scale[idx]  # type: ignore[index]
        g = None if not self.has_guide else self.guide_radius_mm[idx]  # type: ignore[index]
        ax = None if self.guide_axis_unit is None else self.guide_axis_unit[idx]
        # a bound measured on all the strings is that set's; a subset of six has none (nothing to check)
        c = self.length_error_bound_mm
        c = None if c is None or len(idx) <= N_LEGS else c[idx]
        return Geometry(
            self.base_mm[idx], self.helmet_mm[idx], self.dl_mm[idx], name=name or self.name, length_scale=k,
            guide_radius_mm=g, guide_axis_unit=ax, length_error_bound_mm=c,
        )  # fmt: skip

    @property
    def has_length_scale(self) -> bool:
        """Some k_i differs from 1 (a paper+scale calibration)."""
        assert self.length_scale is not None
        return bool(np.any(self.length_scale != 1.0))

    def lengths_from_raw_mm(self, raw_mm: np.ndarray) -> np.ndarray:
        """(..., n) raw readings -> geometric lengths k_i * raw + dL_i (mm); exactly raw + dL_i without a scale."""
        raw = np.asarray(raw_mm, dtype=float)
        if not self.has_length_scale:
            return raw + self.dl_mm
        return raw * self.length_scale + self.dl_mm

    @property
    def params(self) -> np.ndarray:
        """(n, 7) per-leg parameter rows [Bx, By, Bz, Hx, Hy, Hz, dL] (the paper's theta_i)."""
        return np.concatenate([self.base_mm, self.helmet_mm, self.dl_mm[:, None]], axis=1)

    @property
    def has_guide(self) -> bool:
        """Some exit guide has a radius above 0."""
        assert self.guide_radius_mm is not None
        return bool(np.any(self.guide_radius_mm > 0))

    @property
    def guide_axis(self) -> np.ndarray:
        """(n, 3) a_i: the fitted axes (``guide_axis_unit``) or else each string's unit direction at the nominal pose,
        (H_i - B_i) / ||H_i - B_i||."""
        if self.guide_axis_unit is not None:
            return self.guide_axis_unit
        v = self.helmet_mm - self.base_mm
        return v / np.linalg.norm(v, axis=1, keepdims=True)

    @property
    def fk_base(self) -> np.ndarray:
        """What FK takes as B: ``base_mm`` (n, 3) without a guide (the very array); with one (n, 7) rows
        [Bx, By, Bz, r_i, a_x, a_y, a_z] (kinematics/fk.py applies r_i phi_i where r_i > 0)."""
        if not self.has_guide:
            return self.base_mm
        assert self.guide_radius_mm is not None
        return np.ascontiguousarray(
            np.concatenate([self.base_mm, self.guide_radius_mm[:, None], self.guide_axis], axis=1)
        )

    def with_guide(self, guide_radius_mm: np.ndarray | None, guide_axis_unit: np.ndarray | None = None) -> Geometry:
        """The same geometry with these exit-guide radii (None: none) and axes (None: the nominal directions)."""
        return Geometry(
            self.base_mm,
            self.helmet_mm,
            self.dl_mm,
            name=self.name,
            length_scale=self.length_scale,
            guide_radius_mm=guide_radius_mm,
            guide_axis_unit=guide_axis_unit,
            length_error_bound_mm=self.length_error_bound_mm,
        )

    def with_length_error_bounds(self, bounds_mm: np.ndarray | None) -> Geometry:
        """The same geometry with these per-string length-error bounds (mm; None: none measured)."""
        return Geometry(
            self.base_mm, self.helmet_mm, self.dl_mm, name=self.name, length_scale=self.length_scale,
            guide_radius_mm=self.guide_radius_mm, guide_axis_unit=self.guide_axis_unit,
            length_error_bound_mm=bounds_mm,
        )  # fmt: skip

    def with_name(self, name: str) -> Geometry:
        return Geometry(
            self.base_mm,
            self.helmet_mm,
            self.dl_mm,
            name=name,
            length_scale=self.length_scale,
            guide_radius_mm=self.guide_radius_mm,
            guide_axis_unit=self.guide_axis_unit,
            length_error_bound_mm=self.length_error_bound_mm,
        )

    def to_dict(self) -> dict:
        legs = [
            {"B_mm": self.base_mm[i].tolist(), "H_mm": self.helmet_mm[i].tolist(), "dL_mm": float(self.dl_mm[i])}
            for i in range(self.n_legs)
        ]
        if self.has_length_scale:
            assert self.length_scale is not None
            for i in range(self.n_legs):
                legs[i]["length_scale"] = float(self.length_scale[i])
        if self.has_guide:
            assert self.guide_radius_mm is not None
            for i in range(self.n_legs):
                legs[i]["guide_radius_mm"] = float(self.guide_radius_mm[i])
                if self.guide_axis_unit is not None:
                    legs[i]["guide_axis"] = self.guide_axis_unit[i].tolist()
        if self.length_error_bound_mm is not None:
            for i in range(self.n_legs):
                legs[i]["length_error_bound_mm"] = float(self.length_error_bound_mm[i])
        return {"name": self.name, "legs": legs}

    def digest(self) -> str:
        """A short content hash of the parameters (not the name); the scale enters only when it is not all 1."""
        h = hashlib.sha256(np.ascontiguousarray(self.params).tobytes())
        if self.has_length_scale:
            assert self.length_scale is not None
            h.update(np.ascontiguousarray(self.length_scale).tobytes())
        if self.has_guide:
            assert self.guide_radius_mm is not None
            h.update(b"guide")
            h.update(np.ascontiguousarray(self.guide_radius_mm).tobytes())
            if self.guide_axis_unit is not None:
                h.update(b"axis")
                h.update(np.ascontiguousarray(self.guide_axis_unit).tobytes())
        if self.length_error_bound_mm is not None:  # it changes what the core accepts: part of the calibration
            h.update(b"bound")
            h.update(np.ascontiguousarray(self.length_error_bound_mm).tobytes())
        return h.hexdigest()[:16]
