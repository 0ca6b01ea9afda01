"""The accuracy evaluation: recorded lengths -> batch FK with two geometries -> the paper's tables.

One evaluation for both its users: the control plane's evaluation job (api/evaluation_job.py: lengths measured
through the positioner) and ``stringpose reproduce-paper`` (calibration/reproduce.py: lengths from the simulated
rig). ``evaluate_geometry`` is the step they share (FK seeded at the nominal reading -> tare -> accuracy table ->
FK failures); ``evaluation_report``, ``model_comparison``, ``table_text`` and ``plot_png`` are the REST report.

Inputs per motion kind (translation / rotation): the test poses' displacement (mm or deg), the averaged raw
lengths recorded there (n, 6) and the robot's ground truth in the ring frame (n, 6); plus the raw lengths at
the nominal pose. Both geometries are solved offline with batch FK from the same recordings
(``evaluate_geometry``, the step reproduce-paper scores its simulated rig with):

* calibrated: FK with the evaluated calibration (lengths + its dL), no tare;
* designed (uncalibrated): FK with the designed geometry (dL = 0), tared at its own reading at the nominal
  pose (the raw uncalibrated FK puts the helmet millimetres off at nominal, which would swamp the paper's
  magnitude-difference errors).

FK is seeded, for every pose, with its geometry's reading at nominal. Poses where FK does not converge are
counted and left out of the RMS, never scored.

Each test pose (its ground truth) is also marked with its **region** in the evaluated calibration's workspace
(kinematics/workspace.py, the configured workspace and gate): ``valid``, ``ambiguous`` (another solution of the
same lengths lies inside the workspace: the core published it only because continuity from the previous pose
picked it out; after an outage there it would be AMBIGUOUS until the helmet moves away), ``singular`` (the core
flags it NEAR_SINGULAR) or ``outside``. Per pose in ``calibrated[kind]["region"]``, per shell in each row's
``regions`` and in the table, in total in ``regions``: an error that grows there is the geometry, not the
calibration.

**Models side by side** (``model_comparison``): the same recordings solved, calibrated (no tare), with other
geometries too: every model the evaluated calibration's job fitted next to the one it stored (the report's
``model_selection``, each with its geometry) and any calibrations asked for by id. No extra robot time: FK is
offline. Each gets dt, dtheta and eps per shell, beside the paper's printed calibrated columns (Tables 3 and 4);
``table_text`` prints them as one table per motion and ``plot_png`` adds a row of eps per shell for each model with
the paper's numbers dashed.

**Two judges** (calibration/judges.py): the robot's report (``truth_ring``: what a real rig can measure) always;
on the twin also the true pose (``true_pose_ring`` in the recordings: the emulated positioner reads it from the
emulator's truth with each measurement). Then every section has ``against_truth`` (rows and overall, the same
measures) beside its robot-judged rows, the summary the calibrated eps against the truth, and ``table_text`` /
``plot_png`` show both (the truth dotted). The models side by side are also compared **shell by shell** with the
paper model (the entry whose model is ``paper``): ``models.shell_selection[judge]`` says which one the paper's eps
per shell supports and why the others are not chosen (judges.select_by_shells). The evaluation's test poses serve
as the held-out shells here: the calibration never saw them, and the choice is reported, not applied.
"""

from __future__ import annotations

import io
import math
import textwrap
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..kinematics import workspace as ws
from ..kinematics.fk import STATUS_NAMES, BatchFkResult, FkResult
from ..kinematics.geometry import Geometry
from ..kinematics.redundant import pose_from_lengths_any, poses_from_lengths_any
from .metrics import AccuracyTable, accuracy_table, pose_errors, poses_relative_to

KINDS = ("translation", "rotation")
UNITS = {"translation": "mm", "rotation": "deg"}
SYMBOL = {"translation": "T", "rotation": "R"}


# The paper's Tables 3 and 4 as printed: rows r = 1..10 then "Overall RMS";
# columns dt, dtheta (deg), eps uncalibrated, then dt, dtheta, eps calibrated.
PAPER_TABLE3 = np.array(
    [
        [0.12, 0.04, 0.18, 0.09, 0.01, 0.11],
        [0.22, 0.05, 0.31, 0.12, 0.02, 0.17],
        [0.30, 0.06, 0.41, 0.15, 0.03, 0.20],
        [0.39, 0.08, 0.52, 0.15, 0.03, 0.20],
        [0.49, 0.09, 0.65, 0.18, 0.04, 0.24],
        [0.56, 0.11, 0.75, 0.25, 0.04, 0.32],
        [0.65, 0.13, 0.87, 0.25, 0.05, 0.33],
        [0.76, 0.14, 1.00, 0.28, 0.06, 0.38],
        [0.84, 0.16, 1.11, 0.30, 0.06, 0.41],
        [0.93, 0.18, 1.25, 0.34, 0.07, 0.47],
        [0.59, 0.11, 0.78, 0.22, 0.05, 0.30],
    ]
)
PAPER_TABLE4 = np.array(
    [
        [0.13, 0.05, 0.22, 0.08, 0.04, 0.14],
        [0.17, 0.11, 0.36, 0.09, 0.05, 0.18],
        [0.25, 0.16, 0.53, 0.11, 0.07, 0.22],
        [0.37, 0.22, 0.75, 0.13, 0.07, 0.26],
        [0.46, 0.28, 0.95, 0.15, 0.09, 0.30],
        [0.59, 0.34, 1.18, 0.20, 0.11, 0.39],
        [0.74, 0.41, 1.46, 0.23, 0.12, 0.44],
        [0.94, 0.49, 1.79, 0.29, 0.15, 0.55],
        [1.16, 0.58, 2.16, 0.33, 0.18, 0.65],
        [1.49, 0.75, 2.80, 0.41, 0.21, 0.78],
        [0.76, 0.40, 1.45, 0.23, 0.12, 0.44],
    ]
)


class NominalNotConverged(ValueError):
    """FK with a geometry does not converge at the nominal reading: the geometry does not fit this rig."""


@dataclass(frozen=True)
class GeometryRun:
    """One geometry's FK over a test set and its scores: what both evaluations are made of.

    nominal: FK at the nominal reading (the seed of every pose, and the tare); fk: the batch FK of the test poses;
    poses: its poses, relative to ``nominal`` when tared; table: the accuracy table over the converged poses."""

    nominal: FkResult
    fk: BatchFkResult
    poses: np.ndarray
    table: AccuracyTable

    @property
    def converged(self) -> np.ndarray:
        return self.fk.converged

    def failures(self, displacement: np.ndarray) -> list[dict[str, Any]]:
        """The poses FK did not converge on (left out of every RMS): index, displacement, status, residual."""
        return [
            {
                "index": int(k),
                "displacement": float(displacement[k]),
                "status": STATUS_NAMES[int(self.fk.status[k])],
                "residual_mm": float(self.fk.residual_mm[k]),
            }
            for k in np.flatnonzero(~self.fk.converged)
        ]


def nominal_reading(geometry: Geometry, nominal_raw_mm: np.ndarray) -> FkResult:
    """FK with ``geometry`` at the nominal reading (the tracking state a system homed there starts from), or
    NominalNotConverged."""
    nominal = pose_from_lengths_any(geometry.lengths_from_raw_mm(nominal_raw_mm), geometry)
    if not nominal.converged:
        raise NominalNotConverged(
            f"FK with geometry {geometry.name!r} does not converge at the nominal reading ({nominal.status_name}); "
            "the geometry does not fit this rig"
        )
    return nominal


def evaluate_geometry(
    geometry: Geometry,
    raw_lengths_mm: np.ndarray,
    truth: np.ndarray,
    displacement: np.ndarray,
    nominal_raw_mm: np.ndarray,
    tare: bool,
) -> GeometryRun:
    """Score ``geometry`` on a test set: (n, 6) raw lengths, (n, 6) ground-truth poses, (n,) displacements.

    FK is seeded, for every pose, with the geometry's reading at nominal (no chaining from pose to pose); tared,
    the poses are taken relative to that reading. Poses where FK does not converge are left out of the table."""
    nominal = nominal_reading(geometry, nominal_raw_mm)
    fk = poses_from_lengths_any(geometry.lengths_from_raw_mm(raw_lengths_mm), geometry, seed=nominal.pose, chain=False)
    poses = poses_relative_to(fk.poses, nominal.pose) if tare else fk.poses
    table = accuracy_table(poses, truth, displacement, fk.converged)
    return GeometryRun(nominal=nominal, fk=fk, poses=poses, table=table)


def _section(
    geometry: Geometry, tare: bool, recordings: dict[str, dict[str, np.ndarray]], nominal_raw: np.ndarray
) -> dict[str, Any]:
    out: dict[str, Any] = {"geometry": geometry.name, "tared_at_nominal": tare}
    for kind, rec in recordings.items():
        run = evaluate_geometry(
            geometry, rec["raw_lengths_mm"], rec["truth_ring"], rec["displacement"], nominal_raw, tare
        )
        failures = run.failures(rec["displacement"])
        out[kind] = {
            **run.table.to_dict(),
            "fk_not_converged": len(failures),
            "fk_failures": failures,
            "poses": run.poses.tolist(),
            "converged": run.converged.tolist(),
        }
        if "true_pose_ring" in rec:  # the twin's second judge
            out[kind]["against_truth"] = accuracy_table(
                run.poses, rec["true_pose_ring"], rec["displacement"], run.converged
            ).to_dict()
        out["nominal_reading_pose"] = run.nominal.pose.tolist()
    return out


def _mark_regions(
    cal: dict[str, Any], geometry: Geometry, recordings: dict[str, dict[str, np.ndarray]], limits: ws.WorkspaceLimits
) -> dict[str, Any]:
    """Region of every test pose's ground truth in ``geometry``'s workspace, into the calibrated section (per
    pose and per shell row); returns the report's ``regions`` summary."""
    out: dict[str, Any] = {
        "geometry": geometry.name,
        "workspace": limits.to_dict(),
        "seed_set": ws.CORE,
        "definition": (
            "region of the ground-truth pose in the evaluated geometry's workspace: valid (the one solution of its "
            "lengths), ambiguous (another solution inside: valid only by continuity), singular (NEAR_SINGULAR), "
            "outside (OUT_OF_WORKSPACE)"
        ),
        "counts": {},
    }
    for kind, rec in recordings.items():
        c = ws.classify(geometry, np.asarray(rec["truth_ring"], dtype=float), limits, ws.CORE, workers=1)
        names = [ws.REGION_NAMES[int(k)] for k in c.region]
        disp = np.asarray(rec["displacement"], dtype=float)
        sec = cal[kind]
        sec["region"] = names
        sec["region_counts"] = ws.region_counts(c.region)
        for row in sec["rows"]:
            row["regions"] = ws.region_counts(c.region[disp == row["displacement"]])
        sec["overall"]["regions"] = sec["region_counts"]
        out["counts"][kind] = sec["region_counts"]
    return out


def evaluation_report(
    recordings: dict[str, dict[str, np.ndarray]],
    nominal_raw_mm: np.ndarray,
    calibrated: Geometry,
    designed: Geometry,
    limits: ws.WorkspaceLimits | None = None,
) -> dict[str, Any]:
    """recordings[kind] = {displacement (n,), raw_lengths_mm (n, 6), truth_ring (n, 6)} -> the report (JSON-able).

    limits: the workspace and gate the test poses' regions are judged in (default: the core's defaults)."""
    cal = _section(calibrated, False, recordings, nominal_raw_mm)
    unc = _section(designed, True, recordings, nominal_raw_mm)
    regions = _mark_regions(cal, calibrated, recordings, limits or ws.WorkspaceLimits())
    summary: dict[str, Any] = {}
    for kind in recordings:
        e_u, e_c = unc[kind]["overall"]["epsilon_mm"], cal[kind]["overall"]["epsilon_mm"]
        summary[kind] = {
            "epsilon_uncalibrated_mm": e_u,
            "epsilon_calibrated_mm": e_c,
            "epsilon_reduction": (1.0 - e_c / e_u) if e_u and math.isfinite(e_u) and math.isfinite(e_c) else None,
            "dt_rms_mm": {"uncalibrated": unc[kind]["overall"]["dt_mm"], "calibrated": cal[kind]["overall"]["dt_mm"]},
            "dtheta_rms_deg": {
                "uncalibrated": unc[kind]["overall"]["dtheta_deg"],
                "calibrated": cal[kind]["overall"]["dtheta_deg"],
            },
            "regions": regions["counts"][kind],
        }
        if "against_truth" in cal[kind]:
            summary[kind]["epsilon_calibrated_against_truth_mm"] = cal[kind]["against_truth"]["overall"]["epsilon_mm"]
            summary[kind]["epsilon_uncalibrated_against_truth_mm"] = unc[kind]["against_truth"]["overall"]["epsilon_mm"]
    judges = ["robot"] + (["truth"] if all("true_pose_ring" in rec for rec in recordings.values()) else [])
    return {
        "judges": judges,
        "summary": summary,
        "calibrated": cal,
        "uncalibrated": unc,
        "recordings": {kind: {k: np.asarray(v).tolist() for k, v in rec.items()} for kind, rec in recordings.items()},
        "nominal_raw_lengths_mm": np.asarray(nominal_raw_mm).tolist(),
        "regions": regions,
        "conventions": (
            "dt = ||t_e|| - ||t_r|| (mm), dtheta = ||log R_e|| - ||log R_r|| (deg), "
            "eps = RMS(dt) + 100 tan(RMS(dtheta)); uncalibrated = designed geometry (paper Table 1, dL = 0) "
            "tared at its nominal reading; calibrated = no tare"
        ),
    }


def paper_printed_calibrated() -> dict[str, dict[int, dict[str, float]]]:
    """The paper's calibrated columns per shell (Tables 3 and 4): {kind: {shell: {dt_mm, dtheta_deg, epsilon_mm}}}."""
    out: dict[str, dict[int, dict[str, float]]] = {}
    for kind, table in (("translation", PAPER_TABLE3), ("rotation", PAPER_TABLE4)):
        out[kind] = {
            r + 1: {"dt_mm": float(table[r, 3]), "dtheta_deg": float(table[r, 4]), "epsilon_mm": float(table[r, 5])}
            for r in range(10)
        }
    return out


def model_comparison(
    recordings: dict[str, dict[str, np.ndarray]],
    nominal_raw_mm: np.ndarray,
    entries: list[dict[str, Any]],
) -> dict[str, Any]:
    """entries: [{label, model, calibration_id, source, geometry: Geometry}] -> the report's ``models`` section.

    Each geometry solves the recordings calibrated (no tare); one whose FK fails at the nominal reading is
    reported with its error, not dropped silently."""
    paper = paper_printed_calibrated()
    out: dict[str, Any] = {
        "definition": "calibrated (no tare) errors of each model on the same recordings; 'paper_printed' are the "
        "paper's calibrated columns of Tables 3 and 4 for the same shells",
        "models": [],
        "paper_printed": {},
    }
    for kind, rec in recordings.items():
        shells = sorted({float(d) for d in np.asarray(rec["displacement"], dtype=float)})
        out["paper_printed"][kind] = [
            {"displacement": d, **paper[kind][int(d)]} if float(d).is_integer() and int(d) in paper[kind] else None
            for d in shells
        ]
    keys = ("displacement", "dt_mm", "dtheta_deg", "epsilon_mm", "n_excluded")
    solved: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]] = {}
    for e in entries:
        item = {k: e[k] for k in ("label", "model", "calibration_id", "source")}
        try:
            sec = _section(e["geometry"], False, recordings, nominal_raw_mm)
        except ValueError as exc:
            item["error"] = str(exc)
            out["models"].append(item)
            continue
        solved[e["label"]] = {
            kind: (np.asarray(sec[kind]["poses"], dtype=float), np.asarray(sec[kind]["converged"], dtype=bool))
            for kind in recordings
        }
        for kind in recordings:
            item[kind] = {
                "rows": [{k: r[k] for k in keys} for r in sec[kind]["rows"]],
                "overall_epsilon_mm": sec[kind]["overall"]["epsilon_mm"],
                "fk_not_converged": sec[kind]["fk_not_converged"],
            }
            if "against_truth" in sec[kind]:
                t = sec[kind]["against_truth"]
                item[kind]["against_truth"] = {
                    "rows": [{k: r[k] for k in keys} for r in t["rows"]],
                    "overall_epsilon_mm": t["overall"]["epsilon_mm"],
                }
        out["models"].append(item)
    out["shell_selection"] = _shell_selection(recordings, entries, solved)
    return out


def _shell_selection(
    recordings: dict[str, dict[str, np.ndarray]],
    entries: list[dict[str, Any]],
    solved: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]],
) -> dict[str, Any]:
    """The models compared with the paper model shell by shell, per judge (judges.select_by_shells); {} unless a
    paper-model entry and another one were solved."""
    from .judges import select_by_shells

    paper = [e["label"] for e in entries if e["model"] == "paper" and e["label"] in solved]
    if not paper or len(solved) < 2:
        return {}
    refs = {"robot": {k: rec["truth_ring"] for k, rec in recordings.items()}}
    if all("true_pose_ring" in rec for rec in recordings.values()):
        refs["truth"] = {k: rec["true_pose_ring"] for k, rec in recordings.items()}
    disp = {k: rec["displacement"] for k, rec in recordings.items()}
    return {
        judge: select_by_shells(solved, ref, disp, baseline=paper[0], judge=judge).to_dict()
        for judge, ref in refs.items()
    }


def _comparison_lines(m: dict[str, Any] | None) -> list[str]:
    if not m or not m.get("models"):
        return []
    lines = ["Models side by side (calibrated, no tare, same recordings; [paper] = the paper's printed columns)"]
    for e in m["models"]:
        if "error" in e:
            lines.append(f"  {e['label']}: not evaluated: {e['error']}")
    ok = [e for e in m["models"] if "error" not in e]
    for kind in KINDS:
        if kind not in m["paper_printed"] or not ok:
            continue
        lines.append(f"  {kind} ({UNITS[kind]}): eps (mm) per shell")
        shells = [r["displacement"] for r in ok[0][kind]["rows"]]
        width = max(len(e["label"]) for e in ok) + 2
        lines.append(f"  {'model':<{width}}" + "".join(f"{d:>7g}" for d in shells) + f"{'overall':>9}")
        for e in ok:
            cells = "".join(f"{_fmt(r['epsilon_mm']):>7}" for r in e[kind]["rows"])
            lines.append(f"  {e['label']:<{width}}{cells}{_fmt(e[kind]['overall_epsilon_mm']):>9}")
        truth = [e for e in ok if "against_truth" in e[kind]]
        if truth:
            lines.append(f"  {kind} ({UNITS[kind]}): eps (mm) per shell against the truth (the twin's)")
            for e in truth:
                t = e[kind]["against_truth"]
                cells = "".join(f"{_fmt(r['epsilon_mm']):>7}" for r in t["rows"])
                lines.append(f"  {e['label']:<{width}}{cells}{_fmt(t['overall_epsilon_mm']):>9}")
        printed = m["paper_printed"][kind]
        cells = "".join(f"{_fmt(p['epsilon_mm']) if p else '     -':>7}" for p in printed)
        lines.append(f"  {'[paper]':<{width}}{cells}")
        for name, key, unit in (("dt", "dt_mm", "mm"), ("dtheta", "dtheta_deg", "deg")):
            lines.append(f"  {kind} ({UNITS[kind]}): {name} ({unit}) per shell")
            for e in ok:
                lines.append(f"  {e['label']:<{width}}" + "".join(f"{_fmt(r[key]):>7}" for r in e[kind]["rows"]))
            lines.append(f"  {'[paper]':<{width}}" + "".join(f"{_fmt(p[key]) if p else '     -':>7}" for p in printed))
    for ss in (m.get("shell_selection") or {}).values():
        lines += textwrap.wrap(
            f"Shell by shell against the paper model ({ss['judge_description']}): {ss['reason']}",
            width=118,
            initial_indent="  ",
            subsequent_indent="    ",
        )
    lines.append("")
    return lines


def _fmt(v: float) -> str:
    return "   nan" if v is None or not math.isfinite(v) else f"{v:6.2f}"


def table_text(report: dict[str, Any]) -> str:
    """The paper's Tables 3 and 4 layout (RMS per displacement shell, uncalibrated | calibrated)."""
    lines: list[str] = []
    cal, unc = report["calibrated"], report["uncalibrated"]
    titles = {
        "translation": "RMS translation error dt (mm) and rotation error dtheta (deg), translational displacements",
        "rotation": "RMS translation error dt (mm) and rotation error dtheta (deg), rotational displacements",
    }
    for kind in KINDS:
        if kind not in cal:
            continue
        s = SYMBOL[kind]
        lines.append(titles[kind])
        lines.append(f"  uncalibrated = {unc['geometry']} (tared at nominal); calibrated = {cal['geometry']}")
        lines.append(f"  {'Displ.':>12} | {'Uncalibrated':^26} | {'Calibrated':^26} |")
        head = f"{'dt_' + s:>8}{'dth_' + s:>9}{'eps_' + s:>9}"
        marked = "region_counts" in cal[kind]  # reports stored before the regions were added have none
        reg_head = f" {'v/a/s':^11} |" if marked else ""
        lines.append(f"  {'(' + UNITS[kind] + ')':>12} | {head} | {head} |{reg_head} FK not converged (unc / cal)")
        rule = "  " + "-" * (74 + (14 if marked else 0))
        lines.append(rule)
        rows = list(zip(unc[kind]["rows"], cal[kind]["rows"], strict=True))
        rows.append((unc[kind]["overall"], cal[kind]["overall"]))
        for k, (ru, rc) in enumerate(rows):
            if k == len(rows) - 1:
                lines.append(rule)
            cells = [f"{_fmt(r['dt_mm']):>8}{_fmt(r['dtheta_deg']):>9}{_fmt(r['epsilon_mm']):>9}" for r in (ru, rc)]
            reg = ""
            if marked:
                rg = rc.get("regions") or {}
                reg = f" {rg.get('valid', 0):>3}/{rg.get('ambiguous', 0):>3}/{rg.get('singular', 0):>3} |"
            excl = (ru["n_excluded"], rc["n_excluded"])
            note = f" {excl[0]} / {excl[1]}" if any(excl) else ""
            lines.append(f"  {ru['label']:>12} | {cells[0]} | {cells[1]} |{reg}{note}")
        red = report["summary"][kind]["epsilon_reduction"]
        lines.append(f"  eps reduced by {100 * red:.1f} %" if red is not None else "  eps reduction: n/a")
        if marked:
            rc = cal[kind]["region_counts"]
            outside = f", {rc['outside']} outside the workspace" if rc.get("outside") else ""
            text = (
                f"test poses by region of {cal['geometry']}'s workspace (v/a/s): {rc['valid']} valid, "
                f"{rc['ambiguous']} ambiguous (another solution inside: valid only by continuity), {rc['singular']} "
                f"singular (NEAR_SINGULAR){outside}, of {sum(rc.values())}"
            )
            lines += textwrap.wrap(text, width=118, initial_indent="  ", subsequent_indent="    ")
        lines.append("")
    lines += _comparison_lines(report.get("models"))
    lines.append(report["conventions"])
    return "\n".join(lines) + "\n"


def plot_png(report: dict[str, Any]) -> bytes:
    """A PNG like the paper's accuracy figure: errors against displacement, before and after calibration."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    kinds = [k for k in KINDS if k in report["calibrated"]]
    comparison = report.get("models") or {}
    compared = [e for e in comparison.get("models", []) if "error" not in e]
    fig = Figure(figsize=(10, 3.6 * (len(kinds) + (1 if compared else 0))), dpi=100)
    axes = fig.subplots(len(kinds) + (1 if compared else 0), 2, squeeze=False)
    for r, kind in enumerate(kinds):
        rec = report["recordings"][kind]
        disp = np.asarray(rec["displacement"], dtype=float)
        truth = np.asarray(rec["truth_ring"], dtype=float)
        for label, sec, color, marker in (
            ("uncalibrated", report["uncalibrated"], "tab:red", "o"),
            ("calibrated", report["calibrated"], "tab:blue", "s"),
        ):
            poses = np.asarray(sec[kind]["poses"], dtype=float)
            ok = np.asarray(sec[kind]["converged"], dtype=bool)
            err = pose_errors(poses[ok], truth[ok])
            rows = sec[kind]["rows"]
            xs = [row["displacement"] for row in rows]
            axes[r, 0].scatter(disp[ok], err.dt_mm, s=8, alpha=0.35, color=color, marker=marker)
            axes[r, 0].plot(xs, [row["dt_mm"] for row in rows], color=color, marker=marker, label=f"{label} (RMS)")
            axes[r, 1].scatter(disp[ok], np.degrees(err.dtheta_rad), s=8, alpha=0.35, color=color, marker=marker)
            axes[r, 1].plot(xs, [row["dtheta_deg"] for row in rows], color=color, marker=marker, label=f"{label} (RMS)")
        unit = UNITS[kind]
        axes[r, 0].set_ylabel("translation error dt (mm)")
        axes[r, 1].set_ylabel("rotation error dtheta (deg)")
        for c in range(2):
            axes[r, c].set_xlabel(f"{kind} displacement ({unit})")
            axes[r, c].axhline(0.0, color="0.6", lw=0.8)
            axes[r, c].grid(True, alpha=0.3)
            axes[r, c].legend(fontsize=8)
        axes[r, 0].set_title(f"{kind}al motion: dt" if kind == "translation" else "rotational motion: dt")
        axes[r, 1].set_title(f"{kind}al motion: dtheta" if kind == "translation" else "rotational motion: dtheta")
    if compared:
        _plot_comparison(axes[len(kinds)], kinds, compared, comparison["paper_printed"])
    fig.suptitle("Accuracy before and after calibration (points: each pose; lines: RMS per shell)")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def _plot_comparison(row: Any, kinds: list[str], compared: list[dict[str, Any]], printed: dict[str, Any]) -> None:
    """One panel per motion: calibrated eps per shell of each model, the paper's printed eps dashed."""
    markers = "sD^vo<>"
    for c, kind in enumerate(kinds[:2]):
        ax = row[c]
        for k, e in enumerate(compared):
            rows = e[kind]["rows"]
            (line,) = ax.plot(
                [r["displacement"] for r in rows],
                [r["epsilon_mm"] for r in rows],
                marker=markers[k % len(markers)],
                label=f"{e['label']} (robot)" if "against_truth" in e[kind] else e["label"],
            )
            if "against_truth" in e[kind]:
                t = e[kind]["against_truth"]["rows"]
                ax.plot(
                    [r["displacement"] for r in t],
                    [r["epsilon_mm"] for r in t],
                    marker=markers[k % len(markers)],
                    ls=":",
                    color=line.get_color(),
                    label=f"{e['label']} (truth)",
                )
        pts = [p for p in printed.get(kind, []) if p]
        if pts:
            ax.plot(
                [p["displacement"] for p in pts],
                [p["epsilon_mm"] for p in pts],
                color="black",
                ls="--",
                marker="x",
                label="the paper (printed)",
            )
        ax.set_xlabel(f"{kind} displacement ({UNITS[kind]})")
        ax.set_ylabel("calibrated eps (mm)")
        ax.set_title(f"models side by side: {kind}")
        ax.set_ylim(bottom=0.0)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    if len(kinds) < 2:
        row[1].set_axis_off()
