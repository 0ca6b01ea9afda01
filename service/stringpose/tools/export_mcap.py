"""``stringpose export-mcap RECORDING OUT.mcap``: a recording as MCAP (Foxglove's schemas, ROS 2's pose messages).

``stringpose export RECORDING --to mcap -o OUT`` writes the same file with the defaults; this command has the MCAP
options (profile, compression, chunk size, scene rate, geometry).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from .common import CliError, run_main


def configure(p: argparse.ArgumentParser) -> None:
    p.description = "Convert a stringpose recording to MCAP (opens in Foxglove; ROS 2 channels for ros2 bag)."
    p.add_argument("recording", type=Path, help="a recording written by `stringpose record`")
    p.add_argument("out", type=Path, help="the MCAP file to write (not overwritten unless --overwrite)")
    p.add_argument("--profile", choices=("foxglove+ros2", "ros2", "foxglove"), default="foxglove+ros2",
                   help="which channels: all (default), only the ROS 2 ones, only the Foxglove ones")  # fmt: skip
    p.add_argument("--compression", choices=("zstd", "lz4", "none"), default="zstd", help="chunk compression (zstd)")
    p.add_argument("--chunk-size", type=int, default=1 << 20, help="bytes per chunk before compression (1 MiB)")
    p.add_argument("--scene-hz", type=float, default=30.0, help="string drawings per second of recording (30)")
    p.add_argument("--geometry", type=Path, help="geometry YAML for the 3D scene (default: the designed geometry)")
    p.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")


def _run(args: argparse.Namespace) -> int:
    from stringpose_client.recording_format import RecordingError

    from ..export.mcap import McapOptions, write

    try:
        options = McapOptions(profile=args.profile, compression=args.compression, chunk_size=args.chunk_size,
                              scene_hz=args.scene_hz, geometry=args.geometry, overwrite=args.overwrite)  # fmt: skip
        report = write(args.recording, args.out, options)
    except (FileNotFoundError, FileExistsError, RecordingError, ValueError) as exc:
        raise CliError(str(exc), code=2) from None
    print(json.dumps(report.as_dict(), indent=1))
    return 0


def main(args: argparse.Namespace) -> int:
    return run_main("export-mcap", _run, args)
