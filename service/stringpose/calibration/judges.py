"""Two judges of accuracy, and choosing a calibration model by the paper's measure per shell.

A real rig can score its measured poses only against the robot's report of where the helmet was: the **robot**
judge (the paper's Tables 3 and 4). A robot with systematic errors (a TCP offset, scale errors, a misregistration:
rig/errors.py) then judges a calibration by how well it reproduces the robot, errors included. The twin also knows
the true pose: the **truth** judge. Both give the same measures (metrics.py: the paper's dt, dtheta and eps per
shell, the full errors beside them); a claim that a model is better than the paper's is made against the truth.

Selection by shells (``select_by_shells``): every candidate model's eps per shell is compared, on the same poses
(paired), with the baseline's (the paper model's). The standard error of each shell's difference is a seeded
bootstrap over that shell's poses (the same resampled poses for both models: eps is an RMS plus the tangent of
an RMS, no closed form). A model is **not chosen** when in any shell its eps exceeds the baseline's by more than
that standard error, or when FK fails on more of a shell's poses than the baseline's; among the rest (the
baseline always among them) the one with the smallest mean ratio eps_model / eps_baseline over all shells is
chosen. The reason names, for every model not chosen, the shells where it lost and by how much.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .metrics import HEAD_RADIUS_MM, AccuracyTable, PoseErrors, accuracy_table, pose_errors

JUDGES = ("robot", "truth")
JUDGE_DESCRIPTIONS = {
    "robot": "against the robot's report (what a real rig can measure)",
    "truth": "against the true pose (only the twin knows it)",
    # reproduce-paper's third judge (references.py): what a rig with a lab's references can measure
    "robot+refs": "against the robot's report with the errors the lab's references fixed taken out",
}


def judged_tables(
    poses_e: np.ndarray, references: dict[str, np.ndarray], displacement: np.ndarray, ok: np.ndarray
) -> dict[str, AccuracyTable]:
    """(n, 6) measured poses scored against each reference (judge -> (n, 6) poses) -> judge -> AccuracyTable."""
    return {judge: accuracy_table(poses_e, ref, displacement, ok) for judge, ref in references.items()}


def epsilon_mm(dt_mm: np.ndarray, dtheta_rad: np.ndarray, axis: int = -1) -> np.ndarray:
    """The paper's eps = RMS(dt) + lever tan(RMS(dtheta)) along ``axis`` (mm)."""
    dt = np.sqrt(np.mean(np.square(dt_mm), axis=axis))
    dth = np.sqrt(np.mean(np.square(dtheta_rad), axis=axis))
    return dt + HEAD_RADIUS_MM * np.tan(dth)


@dataclass(frozen=True)
class ShellDifference:
    """One model against the baseline in one motion's shells (all (n_shells,)): eps of each (mm), the difference
    model - baseline and its bootstrap standard error (mm), poses used (both converged), and the poses of the shell
    FK did not converge on for the model and for the baseline."""

    kind: str
    shells: np.ndarray
    epsilon_mm: np.ndarray
    baseline_epsilon_mm: np.ndarray
    difference_mm: np.ndarray
    difference_se_mm: np.ndarray
    n_used: np.ndarray
    n_failed: np.ndarray
    baseline_n_failed: np.ndarray

    @property
    def ratio(self) -> np.ndarray:
        with np.errstate(divide="ignore", invalid="ignore"):
            return self.epsilon_mm / self.baseline_epsilon_mm

    def lost(self) -> np.ndarray:
        """(n_shells,) bool: where the model is worse than the baseline beyond the rule (module docstring)."""
        with np.errstate(invalid="ignore"):
            worse = ~np.isfinite(self.difference_mm) | (self.difference_mm > self.difference_se_mm)
        return (self.n_failed > self.baseline_n_failed) | worse

    def summary(self, unit: str) -> str:
        """The shells lost, in one phrase ("" when none): which, and the range of the excess and its SE."""
        lost = self.lost()
        if not lost.any():
            return ""
        where = ", ".join(f"{r:g}" for r in self.shells[lost])
        d, se = self.difference_mm[lost], self.difference_se_mm[lost]
        fin = np.isfinite(d)
        text = f"{self.kind} {where} {unit}"
        if fin.any():
            text += (
                f" (eps +{np.min(d[fin]):.3f}..+{np.max(d[fin]):.3f} mm, SE {np.nanmin(se):.3f}..{np.nanmax(se):.3f})"
            )
        n_fail = int(np.sum(np.maximum(self.n_failed - self.baseline_n_failed, 0)))
        if n_fail:
            text += f", FK failing on {n_fail} more poses"
        return text

    def losses(self, unit: str) -> list[str]:
        """Every shell lost, in words (the report's ``rejected``)."""
        out = []
        for k, r in enumerate(self.shells):
            if self.n_failed[k] > self.baseline_n_failed[k]:
                out.append(
                    f"{r:g} {unit}: FK failed on {self.n_failed[k]} poses (baseline {self.baseline_n_failed[k]})"
                )
            elif not np.isfinite(self.difference_mm[k]) or self.difference_mm[k] > self.difference_se_mm[k]:
                out.append(
                    f"{r:g} {unit}: eps {self.epsilon_mm[k]:.3f} against {self.baseline_epsilon_mm[k]:.3f} mm "
                    f"(+{self.difference_mm[k]:.3f} > SE {self.difference_se_mm[k]:.3f})"
                )
        return out

    def to_dict(self) -> dict:
        return {
            "kind": self.kind,
            "shells": self.shells.tolist(),
            "epsilon_mm": self.epsilon_mm.tolist(),
            "baseline_epsilon_mm": self.baseline_epsilon_mm.tolist(),
            "ratio": self.ratio.tolist(),
            "difference_mm": self.difference_mm.tolist(),
            "difference_se_mm": self.difference_se_mm.tolist(),
            "n_used": self.n_used.tolist(),
            "n_failed": self.n_failed.tolist(),
            "baseline_n_failed": self.baseline_n_failed.tolist(),
        }


def shell_difference(
    kind: str,
    errors: PoseErrors,
    ok: np.ndarray,
    baseline_errors: PoseErrors,
    baseline_ok: np.ndarray,
    displacement: np.ndarray,
    rng: np.random.Generator,
    n_boot: int = 400,
) -> ShellDifference:
    """Paired comparison per shell (module docstring): only poses both models converged on enter the eps."""
    d = np.asarray(displacement, dtype=float)
    shells = np.unique(d)
    n_s = shells.size
    eps, eps_b, diff, se = (np.full(n_s, math.nan) for _ in range(4))
    n_used, n_failed, n_failed_b = (np.zeros(n_s, dtype=int) for _ in range(3))
    for k, r in enumerate(shells):
        sel = d == r
        both = sel & ok & baseline_ok
        n_failed[k] = int((sel & ~ok).sum())
        n_failed_b[k] = int((sel & ~baseline_ok).sum())
        idx = np.flatnonzero(both)
        n_used[k] = idx.size
        if idx.size == 0:
            continue
        a = np.stack([errors.dt_mm[idx], errors.dtheta_rad[idx]])
        b = np.stack([baseline_errors.dt_mm[idx], baseline_errors.dtheta_rad[idx]])
        eps[k], eps_b[k] = float(epsilon_mm(a[0], a[1])), float(epsilon_mm(b[0], b[1]))
        diff[k] = eps[k] - eps_b[k]
        if idx.size > 1:
            draw = rng.integers(0, idx.size, size=(n_boot, idx.size))
            boot = epsilon_mm(a[0][draw], a[1][draw]) - epsilon_mm(b[0][draw], b[1][draw])
            se[k] = float(np.std(boot, ddof=1))
    return ShellDifference(kind, shells, eps, eps_b, diff, se, n_used, n_failed, n_failed_b)


@dataclass(frozen=True)
class ShellSelection:
    """The models compared shell by shell with the baseline on one judge's reference poses, the one chosen and why."""

    judge: str
    baseline: str
    chosen: str
    reason: str
    differences: dict[str, dict[str, ShellDifference]]  # model -> kind -> ShellDifference
    mean_ratio: dict[str, float]
    rejected: dict[str, list[str]] = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {
            "judge": self.judge,
            "judge_description": JUDGE_DESCRIPTIONS.get(self.judge, self.judge),
            "baseline": self.baseline,
            "chosen": self.chosen,
            "reason": self.reason,
            "rule": "not chosen: eps above the baseline's by more than the bootstrap SE of the paired difference in "
            "any shell, or FK failing on more poses of a shell; of the rest, the smallest mean eps ratio to the "
            "baseline over all shells",
            "mean_ratio": dict(self.mean_ratio),
            "rejected": {k: list(v) for k, v in self.rejected.items()},
            "models": {m: {k: s.to_dict() for k, s in per.items()} for m, per in self.differences.items()},
        }


UNITS = {"translation": "mm", "rotation": "deg"}


def select_by_shells(
    measured: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]],
    reference: dict[str, np.ndarray],
    displacement: dict[str, np.ndarray],
    baseline: str = "paper",
    judge: str = "robot",
    seed: int = 0,
    n_boot: int = 400,
) -> ShellSelection:
    """measured[model][kind] = ((n, 6) FK poses, (n,) converged) on the held-out shell poses of ``kind``;
    reference[kind] (n, 6) the judge's poses; displacement[kind] (n,) each pose's shell -> ShellSelection.

    The baseline must be among the models; every model is scored on the same poses (module docstring)."""
    if baseline not in measured:
        raise ValueError(f"the baseline model {baseline!r} is not among the models measured ({', '.join(measured)})")
    rng = np.random.default_rng(seed)
    base_err = {k: pose_errors(p, reference[k]) for k, (p, _) in measured[baseline].items()}
    differences: dict[str, dict[str, ShellDifference]] = {}
    mean_ratio: dict[str, float] = {}
    rejected: dict[str, list[str]] = {}
    summaries: dict[str, str] = {}
    for model, per_kind in measured.items():
        differences[model] = {}
        for kind, (poses, ok) in per_kind.items():
            differences[model][kind] = shell_difference(
                kind,
                pose_errors(poses, reference[kind]),
                np.asarray(ok, dtype=bool),
                base_err[kind],
                np.asarray(measured[baseline][kind][1], dtype=bool),
                displacement[kind],
                rng,
                n_boot,
            )
        ratios = np.concatenate([s.ratio for s in differences[model].values()])
        mean_ratio[model] = float(np.mean(ratios)) if np.all(np.isfinite(ratios)) else math.inf
        if model != baseline:
            lost = [f"{kind} {x}" for kind, s in differences[model].items() for x in s.losses(UNITS.get(kind, ""))]
            if lost:
                rejected[model] = lost
                summaries[model] = "; ".join(
                    t for kind, s in differences[model].items() if (t := s.summary(UNITS.get(kind, "")))
                )
    eligible = [m for m in measured if m not in rejected]
    chosen = min(eligible, key=lambda m: (mean_ratio[m], m != baseline))
    parts = [f"{chosen}: mean eps ratio to {baseline} {mean_ratio[chosen]:.3f} over all shells ({judge} judge)"]
    for m in rejected:
        parts.append(f"{m} not chosen (mean ratio {mean_ratio[m]:.3f}): worse than {baseline} in {summaries[m]}")
    for m in eligible:
        if m not in (chosen,):
            parts.append(f"{m} eligible, mean ratio {mean_ratio[m]:.3f}")
    return ShellSelection(
        judge=judge,
        baseline=baseline,
        chosen=chosen,
        reason=". ".join(parts),
        differences=differences,
        mean_ratio=mean_ratio,
        rejected=rejected,
    )


__all__ = [
    "JUDGES",
    "JUDGE_DESCRIPTIONS",
    "ShellDifference",
    "ShellSelection",
    "epsilon_mm",
    "judged_tables",
    "select_by_shells",
    "shell_difference",
]
