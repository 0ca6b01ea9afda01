"""The redundant-strings design's figure: the valid / ambiguous / singular fractions for 6, 7 and 8 strings, the
worst-case sensitivity, and where the strings are (top view of the ring and the helmet, and the side view).

Drawn from :func:`design_report`'s dict alone (matplotlib, Agg backend, imported lazily), like workspace_plot.py.
"""

from __future__ import annotations

import io
from typing import Any

import numpy as np

from .workspace_plot import REGION_COLORS


def plot_png(report: dict[str, Any], dpi: int = 90) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    table = report["table"]
    ns = sorted(int(n) for n in table)
    fig = Figure(figsize=(13.5, 4.6), dpi=dpi)
    axes = fig.subplots(1, 3, gridspec_kw={"left": 0.05, "right": 0.985, "bottom": 0.13, "top": 0.84, "wspace": 0.45})
    ax = axes[0]
    bottom = np.zeros(len(ns))
    for key, color in zip(("valid", "ambiguous", "singular"), REGION_COLORS[:3], strict=True):
        v = np.array([100.0 * table[str(n)][key] for n in ns])
        ax.bar([str(n) for n in ns], v, bottom=bottom, color=color, label=key, edgecolor="#444444", linewidth=0.5)
        for i, (b, h) in enumerate(zip(bottom, v, strict=True)):
            if h >= 4.0:
                ax.text(i, b + h / 2, f"{h:.1f} %", ha="center", va="center", fontsize=8)
        bottom += v
    ax.set_xlabel("strings")
    ax.set_ylabel("% of the workspace")
    ax.set_ylim(0, 100)
    ax.set_title("valid without continuity / ambiguous / singular", fontsize=9)
    ax.legend(fontsize=7, loc="lower right")
    ax2 = ax.twinx()
    ax2.plot(range(len(ns)), [table[str(n)]["worst_mm_per_count"] for n in ns], "k.-", label="worst mm per count")
    ax2.set_ylabel("worst-case mm per count (line)")
    ax2.set_ylim(0, max(table[str(n)]["worst_mm_per_count"] for n in ns) * 1.3)
    B = np.array(report["geometry"]["base_mm"])
    H = np.array(report["geometry"]["helmet_mm"])
    n6 = report["base_strings"]
    for ax, (i, j), title in ((axes[1], (0, 1), "top view (ring frame, nominal pose)"),
                              (axes[2], (0, 2), "side view x-z")):  # fmt: skip
        for k in range(len(B)):
            new = k >= n6
            ax.plot([B[k, i], H[k, i]], [B[k, j], H[k, j]], "-", color="#d7191c" if new else "#2b83ba",
                    linewidth=2.0 if new else 1.2)  # fmt: skip
            ax.plot(B[k, i], B[k, j], "s", color="#333333", markersize=4)
            ax.plot(H[k, i], H[k, j], "o", color="#333333", markersize=4)
            ax.annotate(str(k + 1), (B[k, i], B[k, j]), textcoords="offset points", xytext=(4, 4), fontsize=8)
        ax.set_aspect("equal")
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("y (mm)" if j == 1 else "z (mm)")
        ax.set_title(title + ": ring points squares, helmet points circles, new strings red", fontsize=8)
    fig.suptitle(f"{report['geometry']['name']}: {report['summary']}", fontsize=10)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()
