"""Stewart-platform geometry of the string-encoder rig.

A geometry is six legs. Leg i joins base point ``B_i`` (ring frame, mm) to helmet point ``H_i``
(helmet frame, mm); ``dL_i`` (mm) is the string length offset of the paper's calibration:
the geometric leg length is ``raw reading + dL_i`` (paper eq. for f_i: L_i + dL_i - ||X*H_i - B_i||).
A calibration of the model ``paper+scale`` (calibration/models.py) adds a length scale ``k_i`` per leg: the
geometric length is then ``k_i * raw reading + dL_i``; without one every k_i is exactly 1 and nothing changes
(not in the lengths, the dict, nor the digest).

This module only holds and checks arrays; reading YAML files is done by ``stringpose.config``.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

N_LEGS = 6
MAX_LENGTH_SCALE_ERROR = 0.2  # |k_i - 1| accepted in a geometry


@dataclass(frozen=True)
class Geometry:
    """Attachment points and length offsets.

    base_mm:   (6, 3) B_i in the ring (base) frame, mm
    helmet_mm: (6, 3) H_i in the helmet frame, mm
    dl_mm:     (6,)   string length offsets dL_i, mm
    name:      a label (e.g. ``designed``, ``published-calibration`` or a calibration id)
    length_scale: (6,) k_i, dimensionless (None: all exactly 1); each within MAX_LENGTH_SCALE_ERROR of 1
    """

    base_mm: np.ndarray
    helmet_mm: np.ndarray
    dl_mm: np.ndarray
    name: str = "unnamed"
    length_scale: np.ndarray | None = None

    def __post_init__(self) -> None:
        b = np.array(self.base_mm, dtype=float)
        h = np.array(self.helmet_mm, dtype=float)
        d = np.array(self.dl_mm, dtype=float)
        if b.shape != (N_LEGS, 3) or h.shape != (N_LEGS, 3) or d.shape != (N_LEGS,):
            raise ValueError(
                f"geometry needs base_mm (6, 3), helmet_mm (6, 3), dl_mm (6,); got {b.shape}, {h.shape}, {d.shape}"
            )
        for label, a in (("base_mm", b), ("helmet_mm", h), ("dl_mm", d)):
            if not np.all(np.isfinite(a)):
                raise ValueError(f"geometry {label} holds a non-finite value: {a.tolist()}")
        k = np.ones(N_LEGS) if self.length_scale is None else np.array(self.length_scale, dtype=float)
        if k.shape != (N_LEGS,) or not np.all(np.isfinite(k)):
            raise ValueError(f"geometry length_scale needs 6 finite values, got {k.tolist()}")
        if np.abs(k - 1.0).max() > MAX_LENGTH_SCALE_ERROR:
            raise ValueError(
                f"geometry length_scale {k.tolist()} is more than {MAX_LENGTH_SCALE_ERROR:g} away from 1: no "
                "plausible encoder is that far off its counts per mm"
            )
        for a in (b, h, d, k):
            a.setflags(write=False)
        object.__setattr__(self, "length_scale", k)
        object.__setattr__(self, "base_mm", b)
        object.__setattr__(self, "helmet_mm", h)
        object.__setattr__(self, "dl_mm", d)

    @classmethod
    def from_params(cls, params: np.ndarray, name: str = "unnamed", length_scale: np.ndarray | None = None) -> Geometry:
        """(6, 7) per-leg parameter rows [Bx, By, Bz, Hx, Hy, Hz, dL] (and optionally (6,) k_i) -> Geometry."""
        p = np.asarray(params, dtype=float)
        if p.shape != (N_LEGS, 7):
            raise ValueError(f"per-leg parameters must have shape (6, 7), got {p.shape}")
        return cls(p[:, 0:3], p[:, 3:6], p[:, 6], name=name, length_scale=length_scale)

    @property
    def has_length_scale(self) -> bool:
        """Some k_i differs from 1 (a paper+scale calibration)."""
        assert self.length_scale is not None
        return bool(np.any(self.length_scale != 1.0))

    def lengths_from_raw_mm(self, raw_mm: np.ndarray) -> np.ndarray:
        """(..., 6) raw readings -> geometric lengths k_i * raw + dL_i (mm); exactly raw + dL_i without a scale."""
        raw = np.asarray(raw_mm, dtype=float)
        if not self.has_length_scale:
            return raw + self.dl_mm
        return raw * self.length_scale + self.dl_mm

    @property
    def params(self) -> np.ndarray:
        """(6, 7) per-leg parameter rows [Bx, By, Bz, Hx, Hy, Hz, dL] (the paper's theta_i)."""
        return np.concatenate([self.base_mm, self.helmet_mm, self.dl_mm[:, None]], axis=1)

    def with_name(self, name: str) -> Geometry:
        return Geometry(self.base_mm, self.helmet_mm, self.dl_mm, name=name, length_scale=self.length_scale)

    def to_dict(self) -> dict:
        legs = [
            {"B_mm": self.base_mm[i].tolist(), "H_mm": self.helmet_mm[i].tolist(), "dL_mm": float(self.dl_mm[i])}
            for i in range(N_LEGS)
        ]
        if self.has_length_scale:
            assert self.length_scale is not None
            for i in range(N_LEGS):
                legs[i]["length_scale"] = float(self.length_scale[i])
        return {"name": self.name, "legs": legs}

    def digest(self) -> str:
        """A short content hash of the parameters (not the name); the scale enters only when it is not all 1."""
        h = hashlib.sha256(np.ascontiguousarray(self.params).tobytes())
        if self.has_length_scale:
            assert self.length_scale is not None
            h.update(np.ascontiguousarray(self.length_scale).tobytes())
        return h.hexdigest()[:16]
