"""A cylindrical PET scanner as a table of crystals: where each crystal sits, where a line meets the detector
cylinder, and which crystal is nearest to a point -- the geometry event-level correction re-bins with.

Crystal ``i`` has its centre at ``positions_mm[i]`` (scanner coordinates, mm; z the scanner's axis). The crystals
are taken to lie on one cylinder about the z axis (radius ``radius_mm``) between ``z_min_mm`` and ``z_max_mm``
(the axial extent of the crystal faces: the outermost ring centres plus half a ring pitch). A line of response is
the segment between two crystal centres (no depth of interaction). :func:`cylinder_scanner` builds the regular
scanner the phantom test uses (``ring * n_crystals + k``, crystal ``k`` at angle ``2 pi k / n_crystals``, ring
``r`` at ``z = (r - (n_rings - 1) / 2) * axial_pitch_mm``); :meth:`Scanner.from_positions` takes any crystal table
(a PETSIRD header's or a CASToR look-up table's) and refuses one that is not a cylinder about z.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree


class GeometryError(ValueError):
    """A crystal table that is not a cylindrical scanner about z."""


@dataclass(frozen=True, eq=False)
class Scanner:
    positions_mm: np.ndarray  # (n, 3) crystal centres
    radius_mm: float
    z_min_mm: float
    z_max_mm: float
    name: str = "stringpose cylinder"
    _tree: cKDTree = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "positions_mm", np.ascontiguousarray(self.positions_mm, dtype=np.float64))
        object.__setattr__(self, "_tree", cKDTree(self.positions_mm))

    @property
    def n_crystals_total(self) -> int:
        return len(self.positions_mm)

    @classmethod
    def from_positions(cls, positions_mm: np.ndarray, name: str = "scanner", tolerance: float = 0.02) -> Scanner:
        """A scanner from its crystal centres; GeometryError unless they lie on one cylinder about z (radial
        distances within ``tolerance`` of their median)."""
        p = np.asarray(positions_mm, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3 or len(p) < 4 or not np.isfinite(p).all():
            raise GeometryError(f"a crystal table must be (n >= 4, 3) finite positions, got shape {p.shape}")
        r = np.hypot(p[:, 0], p[:, 1])
        radius = float(np.median(r))
        if not radius > 0 or np.abs(r - radius).max() > tolerance * radius:
            raise GeometryError(
                f"the crystals do not lie on one cylinder about z (radii {r.min():.2f}..{r.max():.2f} mm): "
                "re-binning supports cylindrical scanners only"
            )
        z = np.unique(np.round(p[:, 2], 6))
        half = 0.5 * float(np.min(np.diff(z))) if len(z) > 1 else 1.0
        return cls(p, radius, float(z.min() - half), float(z.max() + half), name)

    def endpoints(self, c1: np.ndarray, c2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The crystal centres of detector pairs (c1, c2): (n, 3), (n, 3)."""
        return self.positions_mm[np.asarray(c1)], self.positions_mm[np.asarray(c2)]

    def line_hits(self, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Where the lines through ``a`` and ``b`` ((n, 3) each) meet the detector cylinder: (h1, h2, inside).

        h1 is the hit on ``a``'s side, h2 on ``b``'s; ``inside`` is False where a line misses the cylinder's
        axial extent at either end (or runs parallel to the axis): such a line is detected by no crystal pair."""
        a = np.asarray(a, dtype=np.float64)
        d = np.asarray(b, dtype=np.float64) - a
        A = d[:, 0] ** 2 + d[:, 1] ** 2
        B = 2 * (a[:, 0] * d[:, 0] + a[:, 1] * d[:, 1])
        C = a[:, 0] ** 2 + a[:, 1] ** 2 - self.radius_mm**2
        disc = B * B - 4 * A * C
        ok = (A > 1e-12) & (disc > 0)
        sq = np.sqrt(np.where(ok, disc, 0.0))
        A_ = np.where(ok, A, 1.0)
        s1 = (-B - sq) / (2 * A_)  # the root towards a (smaller parameter)
        s2 = (-B + sq) / (2 * A_)
        # keep h1 on a's side: the endpoint nearer to a along the line (a lies between the two roots or beyond)
        h1 = a + s1[:, None] * d
        h2 = a + s2[:, None] * d
        inside = ok & (h1[:, 2] >= self.z_min_mm) & (h1[:, 2] <= self.z_max_mm)
        inside &= (h2[:, 2] >= self.z_min_mm) & (h2[:, 2] <= self.z_max_mm)
        return h1, h2, inside

    def nearest(self, points_mm: np.ndarray) -> np.ndarray:
        """The index of the crystal whose centre is nearest to each point ((n, 3) -> (n,) int64)."""
        if len(points_mm) == 0:
            return np.zeros(0, dtype=np.int64)
        return self._tree.query(np.asarray(points_mm, dtype=np.float64))[1].astype(np.int64)

    def rebin(self, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The detector pair nearest to each line through a, b: (c1, c2, inside); c1, c2 are -1 where the line
        leaves the scanner (``inside`` False)."""
        h1, h2, inside = self.line_hits(a, b)
        c1 = np.full(len(a), -1, dtype=np.int64)
        c2 = np.full(len(a), -1, dtype=np.int64)
        c1[inside] = self.nearest(h1[inside])
        c2[inside] = self.nearest(h2[inside])
        same = inside & (c1 == c2)  # a line grazing the cylinder: no coincidence between two crystals
        inside &= ~same
        c1[same] = c2[same] = -1
        return c1, c2, inside


def cylinder_scanner(
    radius_mm: float = 150.0, n_crystals: int = 480, n_rings: int = 40, axial_pitch_mm: float = 2.0
) -> Scanner:
    """The regular cylinder: ``n_crystals`` a ring, ``n_rings`` rings ``axial_pitch_mm`` apart, centred on z = 0.
    Crystal id ``ring * n_crystals + k``."""
    if not (radius_mm > 0 and n_crystals >= 8 and n_rings >= 1 and axial_pitch_mm > 0):
        raise ValueError("a cylinder scanner needs radius > 0, >= 8 crystals a ring, >= 1 ring, pitch > 0")
    phi = 2 * np.pi * np.arange(n_crystals) / n_crystals
    z = (np.arange(n_rings) - (n_rings - 1) / 2) * axial_pitch_mm
    zz, pp = np.meshgrid(z, phi, indexing="ij")
    pos = np.stack([radius_mm * np.cos(pp).ravel(), radius_mm * np.sin(pp).ravel(), zz.ravel()], axis=1)
    half = n_rings * axial_pitch_mm / 2
    return Scanner(pos, float(radius_mm), -half, half, f"cylinder r{radius_mm:g} {n_crystals}x{n_rings}")
