"""Stewart-platform geometry of the string-encoder rig.

A geometry is six legs. Leg i joins base point ``B_i`` (ring frame, mm) to helmet point ``H_i``
(helmet frame, mm); ``dL_i`` (mm) is the string length offset of the paper's calibration:
the geometric leg length is ``raw reading + dL_i`` (paper eq. for f_i: L_i + dL_i - ||X*H_i - B_i||).

This module only holds and checks arrays; reading YAML files is done by ``stringpose.config``.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

N_LEGS = 6


@dataclass(frozen=True)
class Geometry:
    """Attachment points and length offsets.

    base_mm:   (6, 3) B_i in the ring (base) frame, mm
    helmet_mm: (6, 3) H_i in the helmet frame, mm
    dl_mm:     (6,)   string length offsets dL_i, mm
    name:      a label (e.g. ``designed``, ``published-calibration`` or a calibration id)
    """

    base_mm: np.ndarray
    helmet_mm: np.ndarray
    dl_mm: np.ndarray
    name: str = "unnamed"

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
        for a in (b, h, d):
            a.setflags(write=False)
        object.__setattr__(self, "base_mm", b)
        object.__setattr__(self, "helmet_mm", h)
        object.__setattr__(self, "dl_mm", d)

    @classmethod
    def from_params(cls, params: np.ndarray, name: str = "unnamed") -> Geometry:
        """(6, 7) per-leg parameter rows [Bx, By, Bz, Hx, Hy, Hz, dL] -> Geometry."""
        p = np.asarray(params, dtype=float)
        if p.shape != (N_LEGS, 7):
            raise ValueError(f"per-leg parameters must have shape (6, 7), got {p.shape}")
        return cls(p[:, 0:3], p[:, 3:6], p[:, 6], name=name)

    @property
    def params(self) -> np.ndarray:
        """(6, 7) per-leg parameter rows [Bx, By, Bz, Hx, Hy, Hz, dL] (the paper's theta_i)."""
        return np.concatenate([self.base_mm, self.helmet_mm, self.dl_mm[:, None]], axis=1)

    def with_name(self, name: str) -> Geometry:
        return Geometry(self.base_mm, self.helmet_mm, self.dl_mm, name=name)

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "legs": [
                {"B_mm": self.base_mm[i].tolist(), "H_mm": self.helmet_mm[i].tolist(), "dL_mm": float(self.dl_mm[i])}
                for i in range(N_LEGS)
            ],
        }

    def digest(self) -> str:
        """A short content hash of the parameters (not the name)."""
        return hashlib.sha256(np.ascontiguousarray(self.params).tobytes()).hexdigest()[:16]
