"""``stringpose workspace``: where in the workspace the core can trust a pose, for one geometry (offline).

    stringpose workspace [--config FILE] [--geometry FILE | --calibration ID] [--max-translation-mm 15]
                         [--max-rotation-deg 15] [--poses 2000] [--seed 0] [--seeds core|dense] [--grid 41]
                         [--plot F.png] [--json]
    stringpose workspace --design [--strings 8] [--write-geometry F.yaml] [--plot F.png] [--poses 600] ...

Fractions of the workspace that are singular (sigma_min below the NEAR_SINGULAR gate), ambiguous (another solution
of the same lengths inside the workspace: the core cannot acquire the pose by search, only track into it) and
valid; the pose error per count of length error; where quantization alone keeps the combined error below 0.5 mm;
slices of the workspace as a figure (kinematics/workspace.py says exactly what is computed).

Needs no running rig: the geometry comes from a file, from the calibration store the core reads
(``core.calibration_store``), or by default the store's active calibration (the designed one if none is active,
as the core starts); the workspace and the gate are the config's core settings unless overridden.

``--design`` proposes attachment points for strings 7 (and 8) on top of the geometry (kinematics/redundant_design.py:
on the ring's inner surface and the helmet, lengths inside the encoder window, no two strings within 5 mm; chosen
by conditioning, fault identifiability, separability and the measured unique fraction), prints the table of valid /
ambiguous / singular fractions for 6, 7 and 8 strings (with the protected and separable fractions), and with
``--plot`` writes its figure, with ``--write-geometry`` the proposed geometry file. A geometry of 7 or 8 strings
(``--geometry``) gets that table without a design.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path

from .common import CliError, add_config_arg, load_settings, run_main


def configure(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Workspace analysis of a geometry: the fractions of the workspace where a pose is singular, ambiguous "
        "(another solution of its lengths inside the workspace) or valid, the pose error per count of length "
        "error, the region where quantization alone keeps eps below 0.5 mm, and slices as a figure. Offline: "
        "reads the calibration store, needs no running rig."
    )
    add_config_arg(p)
    src = p.add_mutually_exclusive_group()
    src.add_argument("--geometry", type=Path, metavar="FILE", help="a geometry YAML file (e.g. config/geometry-*.yaml)")
    src.add_argument(
        "--calibration",
        metavar="ID",
        help="a calibration of the store (core.calibration_store); 'designed' (paper Table 1) and 'paper-table2' "
        "work without a store. Default: the store's active calibration, else the designed geometry",
    )
    p.add_argument("--max-translation-mm", type=float, help="workspace: largest |t| (default: core.max_translation_mm)")
    p.add_argument(
        "--max-rotation-deg", type=float, help="workspace: largest Euler angle (default: core.max_rotation_deg)"
    )
    p.add_argument("--min-sigma", type=float, help="the NEAR_SINGULAR gate (default: core.min_jacobian_sigma)")
    p.add_argument(
        "--poses",
        type=int,
        help="uniform random poses of the workspace (2000; 600 with --design or a 7- or 8-string geometry)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the random poses (0)")
    p.add_argument(
        "--seeds",
        choices=("core", "dense"),
        default="core",
        help="search seeds: the core's own (validated up to 15 mm / 15 deg; default) or the dense 4^6 grid (for a "
        "larger workspace; ~100x slower)",
    )
    p.add_argument("--grid", type=int, default=41, help="cells per side of each slice (41)")
    p.add_argument("--no-slices", action="store_true", help="only the Monte-Carlo figures (no slices, no --plot)")
    p.add_argument("--plot", type=Path, metavar="F.png", help="save the slices as a figure (PNG) here")
    p.add_argument("--json", action="store_true", help="print the report as one JSON object instead of the table")
    p.add_argument(
        "--design",
        action="store_true",
        help="propose attachment points for redundant strings (7, 8) "
        "on top of the geometry, and print the table for 6..--strings strings",
    )
    p.add_argument("--strings", type=int, default=8, choices=(7, 8), help="with --design: strings in all (8)")
    p.add_argument("--write-geometry", type=Path, metavar="F.yaml", help="with --design: write the proposed geometry")
    p.add_argument("--design-poses", type=int, default=40, help="with --design: poses each candidate is scored on (40)")
    p.add_argument("--design-step-deg", type=float, default=30.0, help="with --design: the candidates' angle step (30)")


def resolve_geometry(args: argparse.Namespace, settings):
    """(geometry, where it came from) for --geometry / --calibration / the default."""
    from ..calibration.store import DESIGNED_ID, PAPER_TABLE2_ID, CalibrationStore, StoreError
    from ..config import PUBLISHED_CALIBRATION_FILE, load_geometry

    def paper(cal_id: str):
        path = settings.rig.designed_geometry if cal_id == DESIGNED_ID else PUBLISHED_CALIBRATION_FILE
        return load_geometry(path).with_name(cal_id), f"{cal_id} ({path})"

    if args.geometry is not None:
        try:
            return load_geometry(args.geometry), str(args.geometry)
        except (OSError, ValueError) as exc:
            raise CliError(f"--geometry {args.geometry}: {exc}", code=2) from None
    root = Path(settings.core.calibration_store)
    store = CalibrationStore(root, settings.rig.id)
    if args.calibration:
        try:
            return store.get(args.calibration).to_geometry(), f"calibration {args.calibration} (store {store.dir})"
        except StoreError as exc:
            if args.calibration in (DESIGNED_ID, PAPER_TABLE2_ID) and not store.exists(args.calibration):
                return paper(args.calibration)
            raise CliError(f"--calibration {args.calibration}: {exc}") from None
    try:
        active = store.active_id() if store.active_path.exists() else None
        if active is not None:
            return store.get(active).to_geometry(), f"active calibration {active} (store {store.dir})"
    except StoreError as exc:
        raise CliError(
            f"the store's active calibration is not readable ({exc}); give --calibration or --geometry"
        ) from None
    geometry, where = paper(DESIGNED_ID)
    return geometry, f"{where}: no calibration is active in {store.dir}"


def _limits(args: argparse.Namespace, settings):
    """The workspace and the gate: the config's core settings, each overridden by its option; CliError if bad."""
    from ..kinematics import workspace as ws

    try:
        return ws.WorkspaceLimits.from_settings(
            settings,
            max_translation_mm=args.max_translation_mm,
            max_rotation_rad=None if args.max_rotation_deg is None else math.radians(args.max_rotation_deg),
            min_jacobian_sigma=args.min_sigma,
        )
    except ValueError as exc:
        raise CliError(str(exc), code=2) from None


def _emit(args: argparse.Namespace, report: dict, plot_png, summary_text, written: tuple) -> None:
    """The figure to ``--plot`` (if asked), then the report: one JSON object, or the table, where the geometry came
    from and the files written (``written``: (label, path or None) pairs)."""
    if args.plot is not None:
        try:
            args.plot.write_bytes(plot_png(report))
        except OSError as exc:
            raise CliError(f"cannot write the plot to {args.plot}: {exc.strerror}") from None
    if args.json:
        sys.stdout.write(json.dumps(report, allow_nan=False) + "\n")
        return
    print(summary_text(report))
    print(f"  geometry from {report['source']}")
    for label, path in written:
        if path is not None:
            print(f"{label} {path}")


def _redundant(args: argparse.Namespace, settings, geometry, where: str) -> int:
    """--design, or a 7- or 8-string geometry: the redundant strings' table (and the design)."""
    from ..core.acquisition import Limits
    from ..kinematics import redundant_design as rdd
    from ..kinematics.redundant_plot import plot_png

    lim = _limits(args, settings)
    if args.poses is not None and not 1 <= args.poses <= 100_000:
        raise CliError(f"--poses must be 1 .. 100000 for the redundant strings' table, got {args.poses}", code=2)
    window = Limits()
    space = rdd.DesignSpace(
        max_translation_mm=lim.max_translation_mm, max_rotation_deg=math.degrees(lim.max_rotation_rad),
        min_length_mm=window.min_length_mm, max_length_mm=window.max_length_mm, min_sigma=lim.min_jacobian_sigma,
        counts_per_mm=lim.counts_per_mm, poses=args.poses or 600, seed=args.seed, angle_step_deg=args.design_step_deg,
    )  # fmt: skip
    if not 4 <= args.design_poses <= 2000:
        raise CliError(f"--design-poses must be 4 .. 2000, got {args.design_poses}", code=2)
    if not 5.0 <= args.design_step_deg <= 90.0:
        raise CliError(f"--design-step-deg must be 5 .. 90, got {args.design_step_deg:g}", code=2)
    result, base = _design_or_table(args, geometry, space, where)
    report = rdd.design_report(result, base, space)
    report["source"] = where
    if args.write_geometry is not None:
        if not args.design:
            raise CliError("--write-geometry writes a design; add --design", code=2)
        try:
            args.write_geometry.write_text(rdd.geometry_yaml(report, base, f"{base.name}-plus-{len(result.added)}"))
        except OSError as exc:
            raise CliError(f"cannot write {args.write_geometry}: {exc.strerror}") from None
    _emit(args, report, plot_png, rdd.summary_text,
          (("geometry written to", args.write_geometry), ("plot saved to", args.plot)))  # fmt: skip
    return 0


def _design_or_table(args: argparse.Namespace, geometry, space, where: str):
    """(the design's result, the six-string geometry under it): with --design, strings added to a six-string
    geometry; else the table of a 7- or 8-string geometry for 6 .. all of its strings."""
    from ..kinematics import redundant_design as rdd

    if args.design and geometry.n_legs != 6:
        raise CliError(f"--design adds strings to a six-string geometry; {where} has {geometry.n_legs}", code=2)
    poses = rdd.sample_poses(space, space.poses, space.seed)
    if args.design:
        sp_design = dataclasses.replace(space, poses=args.design_poses)
        result = rdd.design(geometry, sp_design, args.strings, keep=3, rank_poses=args.design_poses)
        result.table = {n: rdd.classify(result.geometry.subset(range(n)), poses, space)
                        for n in range(geometry.n_legs, args.strings + 1)}  # fmt: skip
        return result, geometry
    table = {n: rdd.classify(geometry.subset(range(n)), poses, space) for n in range(6, geometry.n_legs + 1)}
    return rdd.DesignResult(geometry, [], table, 0.0), geometry.subset(range(6), name=f"{geometry.name} strings 1-6")


def _main(args: argparse.Namespace) -> int:
    from ..kinematics import workspace as ws
    from ..kinematics.workspace_plot import plot_png

    settings = load_settings(args)
    if args.design or args.write_geometry is not None:
        geometry, where = resolve_geometry(args, settings)
        return _redundant(args, settings, geometry, where)
    poses_given = args.poses
    if args.poses is None:
        args.poses = 2000
    if args.poses < 1 or args.poses > 10_000_000:
        raise CliError(f"--poses must be 1 .. 10000000, got {args.poses}", code=2)
    if args.grid < 3 or args.grid > 401:
        raise CliError(f"--grid must be 3 .. 401, got {args.grid}", code=2)
    if args.plot is not None and args.no_slices:
        raise CliError("--plot draws the slices; drop --no-slices", code=2)
    limits = _limits(args, settings)
    geometry, where = resolve_geometry(args, settings)
    if geometry.redundant:
        args.poses = poses_given
        return _redundant(args, settings, geometry, where)
    report = ws.analyze(geometry, limits, n_poses=args.poses, seed=args.seed, seed_set=args.seeds,
                        n_grid=args.grid, with_slices=not args.no_slices)  # fmt: skip
    report["source"] = where
    _emit(args, report, plot_png, ws.summary_text, (("plot saved to", args.plot),))
    return 0


def main(args: argparse.Namespace) -> int:
    return run_main("workspace", _main, args)
