"""The ``stringpose`` command line.

Each subcommand lives beside the code it drives, in a module with two functions:
``configure(parser: argparse.ArgumentParser) -> None`` and ``main(args: argparse.Namespace) -> int``.
Modules are imported only when their command runs, so ``stringpose --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "reproduce-paper": ("stringpose.calibration.reproduce", "simulate the paper's experiment"),
    "core": ("stringpose.core.main", "run the real-time core: 1 kHz board reads, FK, poses on Zenoh"),
    "emulator": ("stringpose.emulator.cli", "run an emulated DQLA board (UDP) with the rig twin and a UR3"),
    "api": ("stringpose.api.cli", "run the control plane (FastAPI): homing, calibration, evaluation, health"),
    "run": ("stringpose.tools.run", "start emulator, core and API on loopback and supervise them"),
    "demo": ("stringpose.tools.demo", "the emulated rig, homed and calibrated, live in this terminal (./scripts/demo)"),
    "home": ("stringpose.tools.home", "home the encoders through the API, with progress per string"),
    "calibrate": ("stringpose.tools.calibrate", "calibration jobs (plan or dataset), list/show/activate calibrations"),
    "evaluate": ("stringpose.tools.evaluate", "the paper's accuracy test through the API; prints its tables"),
    "workspace": ("stringpose.tools.workspace", "where a geometry's poses are singular, ambiguous or valid (offline)"),
    "watch": ("stringpose.tools.watch", "live view of a rig's poses, rate, lateness and flags (--plain for logs)"),
    "record": ("stringpose.tools.record", "record every pose sample with its timestamps to a file"),
    "ros2": ("stringpose.tools.ros2", "the pose as ROS 2 topics through an rmw_zenohd router (no ROS install needed)"),
    "foxglove": ("stringpose.tools.foxglove", "a Foxglove WebSocket server: live pose, transforms, 3D rig, status"),
    "export-mcap": ("stringpose.tools.export_mcap", "convert a recording to MCAP (Foxglove schemas + ROS 2 pose)"),
    "sync": ("stringpose.tools.sync", "fit a recording's board-to-scanner clock map from the sync code's tags"),
    "export": ("stringpose.tools.export", "a recording's poses for reconstruction: petsird, castor, yrt-pet, csv"),
    "correct": (
        "stringpose.tools.correct",
        "move each list-mode event by the head's pose at its time (CASToR, PETSIRD)",
    ),
    "healthcheck": ("stringpose.tools.healthcheck", "exit 0 if an emulator, core, API or router is healthy (docker)"),
    "router": ("stringpose.tools.router", "a Zenoh router from a zenohd JSON5 file (docker/zenohd.json5), no zenohd needed"),
}

# verbs of a command served by another module: `stringpose emulator [options]` runs the emulator process, while
# `stringpose emulator move|motion|replay|fault|state ...` is a Zenoh client of a running one (tools/emulator_cmd.py)
VERBS: dict[str, tuple[str, tuple[str, ...]]] = {
    "emulator": ("stringpose.tools.emulator_cmd", ("move", "motion", "replay", "fault", "state")),
}


def _usage() -> str:
    width = max(len(n) for n in COMMANDS)
    lines = [
        "usage: stringpose COMMAND [options]",
        "",
        "6-DOF helmet pose from six string encoders, for robotic PET imaging.",
        "",
        "commands:",
    ]
    lines += [f"  {name.ljust(width)}  {help_text}" for name, (_, help_text) in COMMANDS.items()]
    lines += ["", "Run 'stringpose COMMAND --help' for a command's options."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Dispatch to a command module; only that module is imported."""
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0 if argv else 2
    name = argv[0]
    if name not in COMMANDS:
        print(f"stringpose: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module_name, help_text = COMMANDS[name]
    if name in VERBS and len(argv) > 1 and argv[1] in VERBS[name][1]:
        module_name = VERBS[name][0]
        help_text = f"{help_text}: commands to a running one"
    module = importlib.import_module(module_name)
    parser = argparse.ArgumentParser(prog=f"stringpose {name}", description=help_text)
    module.configure(parser)
    args = parser.parse_args(argv[1:])
    return int(module.main(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
