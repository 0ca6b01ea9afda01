"""``stringpose workspace``: where in the workspace the core can trust a pose, for one geometry (offline).

    stringpose workspace [--config FILE] [--geometry FILE | --calibration ID] [--max-translation-mm 15]
                         [--max-rotation-deg 15] [--poses 2000] [--seed 0] [--seeds core|dense] [--grid 41]
                         [--plot F.png] [--json]

Fractions of the workspace that are singular (sigma_min below the NEAR_SINGULAR gate), ambiguous (another solution
of the same lengths inside the workspace: the core cannot acquire the pose by search, only track into it) and
valid; the pose error per count of length error; where quantization alone keeps the combined error below 0.5 mm;
slices of the workspace as a figure (kinematics/workspace.py says exactly what is computed).

Needs no running rig: the geometry comes from a file, from the calibration store the core reads
(``core.calibration_store``), or by default the store's active calibration (the designed one if none is active,
as the core starts); the workspace and the gate are the config's core settings unless overridden.
"""

from __future__ import annotations

import argparse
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
    p.add_argument("--poses", type=int, default=2000, help="uniform random poses of the workspace (2000)")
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


def _main(args: argparse.Namespace) -> int:
    from ..kinematics import workspace as ws

    settings = load_settings(args)
    if args.poses < 1 or args.poses > 10_000_000:
        raise CliError(f"--poses must be 1 .. 10000000, got {args.poses}", code=2)
    if args.grid < 3 or args.grid > 401:
        raise CliError(f"--grid must be 3 .. 401, got {args.grid}", code=2)
    if args.plot is not None and args.no_slices:
        raise CliError("--plot draws the slices; drop --no-slices", code=2)
    try:
        limits = ws.WorkspaceLimits.from_settings(
            settings,
            max_translation_mm=args.max_translation_mm,
            max_rotation_rad=None if args.max_rotation_deg is None else math.radians(args.max_rotation_deg),
            min_jacobian_sigma=args.min_sigma,
        )
    except ValueError as exc:
        raise CliError(str(exc), code=2) from None
    geometry, where = resolve_geometry(args, settings)
    report = ws.analyze(geometry, limits, n_poses=args.poses, seed=args.seed, seed_set=args.seeds,
                        n_grid=args.grid, with_slices=not args.no_slices)  # fmt: skip
    report["source"] = where
    if args.plot is not None:
        from ..kinematics.workspace_plot import plot_png

        try:
            args.plot.write_bytes(plot_png(report))
        except OSError as exc:
            raise CliError(f"cannot write the plot to {args.plot}: {exc.strerror}") from None
    if args.json:
        sys.stdout.write(json.dumps(report, allow_nan=False) + "\n")
    else:
        print(ws.summary_text(report))
        print(f"  geometry from {where}")
        if args.plot is not None:
            print(f"plot saved to {args.plot}")
    return 0


def main(args: argparse.Namespace) -> int:
    return run_main("workspace", _main, args)
