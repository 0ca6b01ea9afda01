#!/usr/bin/env python3
"""Draw how the ring frame (B, the poses' base frame) sits on the scanner: docs/scanner-frame/ring-on-scanner.png.

    .venv/bin/python scripts/scanner-frame-figure.py [--registration FILE.yaml] [-o OUT.png]

Two views of the designed geometry (paper Table 1, config/geometry-designed.yaml): looking down the scanner's
axis, and a cut through it. The scanner is drawn where ``reconstruction.scanner_from_ring`` puts it (the config's,
identity by default): a detector cylinder of 150 mm radius and 80 mm axial length (480 crystals x 40 rings, 2 mm
pitch: the phantom test's scanner), centred on the scanner's origin, its axis along scanner z. The helmet is at
the nominal pose (T_ring_helmet = I). docs/scanner-frame.md explains the figure.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "service"))
sys.path.insert(0, str(REPO / "clients"))

from stringpose.config import designed_geometry, load_settings  # noqa: E402

SCANNER_RADIUS_MM = 150.0
SCANNER_AXIAL_MM = 80.0
RING_COLOR, HELMET_COLOR, SCANNER_COLOR = "tab:blue", "tab:orange", "0.55"


def _axes(ax, origin, R, names, color, length=60.0, dims=(0, 1), label_dx=4.0):
    """Draw the axes of a frame (columns of R) projected on ``dims``; an axis along the view is a dot/cross."""
    o = np.asarray(origin, dtype=float)
    for k in range(3):
        d = R[:, k] * length
        p, q = dims
        if abs(d[p]) + abs(d[q]) < 1e-6 * length:  # along the view direction
            out_of_page = np.cross(np.eye(3)[p], np.eye(3)[q])  # the screen's x cross its y
            toward = float(d @ out_of_page) > 0
            ax.plot(o[p], o[q], marker="o" if toward else "x", ms=9, mfc="none", mec=color, mew=2, color=color)
            ax.annotate(
                f"{names[k]} ({'out of' if toward else 'into'} the page)",
                (o[p], o[q]),
                xytext=(o[p] + label_dx, o[q] - 14),
                color=color,
                fontsize=8,
            )
            continue
        ax.annotate(
            "", xy=(o[p] + d[p], o[q] + d[q]), xytext=(o[p], o[q]), arrowprops=dict(arrowstyle="-|>", color=color, lw=2)
        )
        ax.text(o[p] + 1.12 * d[p], o[q] + 1.12 * d[q], names[k], color=color, fontsize=9, ha="center", va="center")


def draw(T_scanner_ring: np.ndarray, out: Path) -> None:
    g = designed_geometry()
    B = np.asarray(g.base_mm, dtype=float)
    H = np.asarray(g.helmet_mm, dtype=float)  # at the nominal pose the helmet frame is the ring frame
    R = T_scanner_ring[:3, :3]
    t = T_scanner_ring[:3, 3]
    # everything drawn in scanner coordinates
    Bs = B @ R.T + t
    Hs = H @ R.T + t
    origin_ring = t
    fig, (top, side) = plt.subplots(1, 2, figsize=(13, 6.2))

    # --- looking down the scanner axis (scanner z out of the page)
    th = np.linspace(0, 2 * np.pi, 361)
    top.fill(SCANNER_RADIUS_MM * np.cos(th) * 1.08, SCANNER_RADIUS_MM * np.sin(th) * 1.08, color="0.93", zorder=0)
    top.plot(
        SCANNER_RADIUS_MM * np.cos(th),
        SCANNER_RADIUS_MM * np.sin(th),
        color=SCANNER_COLOR,
        lw=2,
        label="scanner detector ring (r 150 mm)",
    )
    ring_r = float(np.hypot(B[:, 0], B[:, 1]).mean())
    c = origin_ring
    top.plot(
        c[0] + ring_r * np.cos(th),
        c[1] + ring_r * np.sin(th),
        color=RING_COLOR,
        lw=1,
        ls="--",
        label=f"ring's string attachments (r {ring_r:.1f} mm)",
    )
    for i in range(6):
        top.plot([Bs[i, 0], Hs[i, 0]], [Bs[i, 1], Hs[i, 1]], color="0.3", lw=1)
    top.scatter(Bs[:, 0], Bs[:, 1], color=RING_COLOR, zorder=3, label="B_i: on the ring (encoder bodies)")
    top.scatter(Hs[:, 0], Hs[:, 1], color=HELMET_COLOR, zorder=3, label="H_i: on the helmet (nominal pose)")
    for i in range(6):
        top.annotate(
            f"{i}", (Bs[i, 0], Bs[i, 1]), xytext=(6, 4), textcoords="offset points", fontsize=8, color=RING_COLOR
        )
    ident = np.allclose(T_scanner_ring, np.eye(4))
    names = (
        ("x (ring = scanner)", "y (ring = scanner)", "z (ring = scanner)") if ident else ("ring x", "ring y", "ring z")
    )
    _axes(top, origin_ring, R, names, RING_COLOR, dims=(0, 1), label_dx=-60)
    if not ident:
        _axes(
            top,
            (0, 0, 0),
            np.eye(3),
            ("scanner x", "scanner y", "scanner z"),
            "k",
            length=35.0,
            dims=(0, 1),
            label_dx=-70,
        )
    top.set_title("looking down the scanner axis (from +z: the subject's head from above)", fontsize=10)
    top.set_xlabel("scanner x (mm)")
    top.set_ylabel("scanner y (mm)")
    top.set_aspect("equal")
    top.set_xlim(-185, 185)
    top.set_ylim(-185, 185)
    top.legend(loc="lower left", fontsize=7.5, framealpha=0.9)
    top.text(150, 165, "subject faces +x\n(leg 0 and 5 in front)", fontsize=8, ha="right")

    # --- a cut through the axis: scanner x (right) and z (up)
    half = SCANNER_AXIAL_MM / 2
    for sx in (-1, 1):
        side.add_patch(
            plt.Rectangle(
                (sx * SCANNER_RADIUS_MM - (0 if sx > 0 else 20), -half),
                20,
                SCANNER_AXIAL_MM,
                color="0.85",
                ec=SCANNER_COLOR,
                lw=1.5,
            )
        )
    side.text(SCANNER_RADIUS_MM + 22, 0, "detectors\n40 rings x 2 mm\n(80 mm axial)", fontsize=8, va="center")
    side.axhline(0, color=SCANNER_COLOR, lw=0.8, ls=":")
    side.axvline(0, color=SCANNER_COLOR, lw=0.8, ls=":")
    side.text(-128, -12, "scanner's axial centre (z = 0)", fontsize=8, color="0.35")
    head_r = 125.0  # the paper's head/helmet sphere, 250 mm diameter, concentric with the ring's at nominal
    side.add_patch(plt.Circle((c[0], c[2]), head_r, fill=False, ec=HELMET_COLOR, lw=1, ls="--"))
    side.text(c[0] - 40, c[2] - head_r + 6, "head sphere (250 mm)", fontsize=8, color=HELMET_COLOR)
    side.add_patch(plt.Circle((c[0], c[2]), 150.0, fill=False, ec=RING_COLOR, lw=1, ls=":"))
    for i in range(6):
        side.plot([Bs[i, 0], Hs[i, 0]], [Bs[i, 2], Hs[i, 2]], color="0.3", lw=1)
    side.scatter(Bs[:, 0], Bs[:, 2], color=RING_COLOR, zorder=3)
    side.scatter(Hs[:, 0], Hs[:, 2], color=HELMET_COLOR, zorder=3)
    zb = float(B[:, 2].mean())
    zh = float(H[:, 2].mean())
    side.annotate(
        f"ring attachment plane z = {zb:.2f} mm",
        (Bs[:, 0].max(), c[2] + zb),
        xytext=(-20, 178),
        textcoords="data",
        fontsize=8,
        color=RING_COLOR,
        arrowprops=dict(arrowstyle="->", color=RING_COLOR),
    )
    side.annotate(
        f"helmet attachment plane z = {zh:.2f} mm",
        (Hs[:, 0].min(), c[2] + zh),
        xytext=(-178, 130),
        textcoords="data",
        fontsize=8,
        color=HELMET_COLOR,
        arrowprops=dict(arrowstyle="->", color=HELMET_COLOR),
    )
    _axes(side, origin_ring, R, names, RING_COLOR, dims=(0, 2), label_dx=8)
    if not ident:
        _axes(side, (0, 0, 0), np.eye(3), ("scanner x", "scanner y", "scanner z"), "k", length=35.0, dims=(0, 2))
    side.text(
        c[0] + 8,
        c[2] - 48,
        "ring origin: centre of the\nring's 300 mm sphere (dotted),\nthe head's at nominal",
        fontsize=8,
        color=RING_COLOR,
    )
    side.set_title("cut through the scanner axis, seen from the subject's right", fontsize=10)
    side.set_xlabel("scanner x (mm)")
    side.set_ylabel("scanner z = scanner axis (mm), up")
    side.set_aspect("equal")
    side.set_xlim(-185, 245)
    side.set_ylim(-160, 200)

    reg = "identity (the default): ring frame = scanner frame" if ident else "from the given config"
    fig.suptitle(f"The ring frame on the scanner -- reconstruction.scanner_from_ring {reg}", fontsize=11)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    print(out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", help="a config whose reconstruction.scanner_from_ring to draw (default: identity)")
    ap.add_argument("-o", "--out", type=Path, default=REPO / "docs" / "scanner-frame" / "ring-on-scanner.png")
    a = ap.parse_args()
    T = np.asarray(load_settings(a.config).reconstruction.scanner_from_ring, dtype=float)
    draw(T, a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
