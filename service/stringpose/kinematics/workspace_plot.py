"""The workspace analysis' figure: its slices, each cell coloured by region, with the quantization bound's contours.

Kept apart from ``workspace.py`` so that the analysis needs no matplotlib (it is imported here, lazily, with the
Agg backend: no display, safe in a server thread). Drawn from the report's JSON alone, so the REST endpoint and
the CLI draw the same figure from what they return.
"""

from __future__ import annotations

import io
from typing import Any

import numpy as np

from .workspace import EPS_THRESHOLD_MM, REGION_NAMES

REGION_COLORS = ("#b8e186", "#fdae61", "#d7191c", "#e6e6e6")  # valid, ambiguous, singular, outside
REGION_LABELS = (
    "valid: the one solution of its lengths",
    "ambiguous: another solution inside (continuity only)",
    "singular: sigma_min below the gate",
    "outside the workspace",
)
EPS_LEVELS_MM = (0.1, 0.2, EPS_THRESHOLD_MM)
SLICE_TITLES = {
    "pitch_roll": "pitch against roll",
    "yaw_pitch": "yaw against pitch",
    "roll_yaw": "roll against yaw",
    "xy": "x-y plane",
    "xz": "x-z plane",
    "yz": "y-z plane",
}


def _grid(rows: list[list[float | None]]) -> np.ndarray:
    return np.array([[np.nan if v is None else v for v in row] for row in rows], dtype=float)


def plot_png(report: dict[str, Any], dpi: int = 90) -> bytes:
    """The report's slices as one PNG (2 rows: rotation planes at zero translation, translation planes at zero
    rotation). Raises ValueError if the report holds no slices."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.colors import BoundaryNorm, ListedColormap
    from matplotlib.figure import Figure

    slices = report.get("slices") or []
    if not slices:
        raise ValueError("the report has no slices (computed without them); nothing to plot")
    ncol = 3
    nrow = -(-len(slices) // ncol)
    height_in = 3.9 * nrow + 1.9
    fig = Figure(figsize=(4.2 * ncol, height_in), dpi=dpi)
    # fixed margins (a layout engine let an x label run into the title below it): 0.95 in for the legend, 1 in for
    # the title, square panels with room for their two-line titles and axis labels
    axes = fig.subplots(nrow, ncol, squeeze=False,
                        gridspec_kw={"left": 0.06, "right": 0.985, "bottom": 0.95 / height_in,
                                     "top": 1.0 - 1.0 / height_in, "hspace": 0.32, "wspace": 0.28})  # fmt: skip
    cmap = ListedColormap(REGION_COLORS)
    norm = BoundaryNorm(np.arange(-0.5, len(REGION_NAMES) + 0.5), cmap.N)
    for k, sl in enumerate(slices):
        _draw_slice(axes[k // ncol, k % ncol], sl, cmap, norm)
    for k in range(len(slices), nrow * ncol):
        axes[k // ncol, k % ncol].set_visible(False)
    fig.suptitle(_suptitle(report), fontsize=11)
    fig.legend(handles=_legend_handles(), loc="lower center", ncol=4, fontsize=8, frameon=False)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def _draw_slice(ax, sl: dict[str, Any], cmap, norm) -> None:
    """One slice into its panel: cells coloured by region, the eps_q contours, the nominal pose, titles."""
    xv = np.asarray(sl["x"]["values"], dtype=float)
    yv = np.asarray(sl["y"]["values"], dtype=float)
    dx = (xv[-1] - xv[0]) / max(1, len(xv) - 1) / 2
    dy = (yv[-1] - yv[0]) / max(1, len(yv) - 1) / 2
    region = np.asarray(sl["region"], dtype=float)
    ax.imshow(region, origin="lower", cmap=cmap, norm=norm, interpolation="nearest", aspect="auto",
              extent=(xv[0] - dx, xv[-1] + dx, yv[0] - dy, yv[-1] + dy))  # fmt: skip
    eps = _grid(sl["eps_q_mm"])
    if np.isfinite(eps).any() and np.nanmin(eps) < max(EPS_LEVELS_MM):
        widths = [0.7 if lv < EPS_THRESHOLD_MM else 1.8 for lv in EPS_LEVELS_MM]
        ax.contour(xv, yv, eps, levels=list(EPS_LEVELS_MM), colors="k", linewidths=widths,
                   linestyles=["dotted", "dashed", "solid"])  # fmt: skip
    ax.plot([0.0], [0.0], marker="+", color="k", markersize=10, mew=1.5)
    fr = sl["fractions"]
    ax.set_title(
        f"{SLICE_TITLES.get(sl['name'], sl['name'])} ({sl['fixed']})\nvalid {100 * fr['valid']:.0f}%  "
        f"ambiguous {100 * fr['ambiguous']:.0f}%  singular {100 * fr['singular']:.0f}%",
        fontsize=9,
    )
    ax.set_xlabel(sl["x"]["label"], fontsize=9)
    ax.set_ylabel(sl["y"]["label"], fontsize=9)
    ax.tick_params(labelsize=8)
    ax.set_box_aspect(1)  # both axes of a slice span the same bound: square is equal aspect


def _suptitle(report: dict[str, Any]) -> str:
    """The figure's title: the geometry, the workspace, the seed set and the whole workspace's fractions."""
    w, g, f = report["workspace"], report["geometry"], report["fractions"]
    return (
        f"Workspace of geometry '{g['name']}': |t| <= {w['max_translation_mm']:g} mm, angles <= "
        f"{w['max_rotation_deg']:g} deg, gate sigma_min >= {w['min_jacobian_sigma']:g}, seeds: "
        f"{report['seed_set']['name']}\nwhole workspace ({report['monte_carlo']['poses']} poses): valid "
        f"{100 * f['valid']:.1f}%, ambiguous {100 * f['ambiguous']:.1f}%, singular {100 * f['singular']:.1f}%"
    )


def _legend_handles() -> list:
    """The legend: the four regions' colours and the eps_q contours' line styles."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    handles = [Patch(facecolor=c, edgecolor="0.5", label=lab) for c, lab in zip(REGION_COLORS, REGION_LABELS,
                                                                                  strict=True)]  # fmt: skip
    handles += [
        Line2D([], [], color="k", lw=1.8, label=f"quantization alone: eps_q = {EPS_THRESHOLD_MM:g} mm"),
        Line2D([], [], color="k", lw=0.7, ls="dashed", label="eps_q = 0.2 mm"),
        Line2D([], [], color="k", lw=0.7, ls="dotted", label="eps_q = 0.1 mm"),
        Line2D([], [], color="k", marker="+", ls="none", markersize=9, label="nominal pose"),
    ]
    return handles
