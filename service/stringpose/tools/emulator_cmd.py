"""``stringpose emulator move|motion|replay|fault|state``: the emulator's Zenoh commands from the command line.

    stringpose emulator move X_MM Y_MM Z_MM A_Z_DEG A_Y_DEG A_X_DEG [--rad] [--speed-mm-s V] [--speed-deg-s W]
    stringpose emulator motion hold|still | walk [--step-hz F --bob-mm A ...] | steps [--hold-s 6 --step-mm 4 ...]
    stringpose emulator replay FILE [--once] [--inline]
    stringpose emulator fault drop|delay|corrupt|duplicate|silent|detach|glitch|drift [...] | fault clear [WHAT]
    stringpose emulator state

Each turns its arguments into one command payload (``emulator/app.py``: ``COMMAND_HELP``, the payloads; docs/
emulator.md), sends it as a query on ``stringpose/<rig>/emulator/cmd/<verb>`` and prints the reply: one line for a
person, or with ``--json`` the reply map as one JSON object on stdout. Bad arguments are refused here before
anything is sent (exit 2); a payload the emulator refuses changes nothing there and exits 1 with its reason; no
emulator answering exits 3. Poses are the helmet in the ring frame (README: frames and units); the command line
takes the angles in degrees (``--rad``: radians), the wire carries radians.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import fields
from pathlib import Path

from .common import CliError, add_config_arg, add_zenoh_args, load_settings, rig_of, zenoh_endpoints

VERBS = ("move", "motion", "replay", "fault", "state")
REPLY_FAULT_KINDS = ("drop", "delay", "corrupt", "duplicate", "silent")
FAULT_KINDS = (*REPLY_FAULT_KINDS, "detach", "glitch", "drift")
EXIT_REFUSED, EXIT_BAD_ARGS, EXIT_NO_EMULATOR = 1, 2, 3


# ---------------------------------------------------------------------------------------------------- parsing
def _finite(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return v


def _nonneg(text: str) -> float:
    v = _finite(text)
    if v < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 0")
    return v


def _positive(text: str) -> float:
    v = _finite(text)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be > 0")
    return v


def _fraction(text: str) -> float:
    v = _finite(text)
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"{text!r} must be a fraction in [0, 1]")
    return v


def _leg(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a leg index (0..7, leg order)") from None
    if not 0 <= v <= 7:  # up to eight strings; the emulator refuses a leg its rig does not have
        raise argparse.ArgumentTypeError(f"leg {v} is not a leg index 0..7 (leg order, 0-based)")
    return v


def _common(p: argparse.ArgumentParser) -> None:
    add_config_arg(p)
    add_zenoh_args(p)
    p.add_argument("--timeout-s", type=_positive, default=5.0, help="how long to wait for the emulator (default 5)")
    p.add_argument("--json", action="store_true", help="print the emulator's reply as one JSON object on stdout")


def _walk_params() -> list[tuple[str, float]]:
    from ..emulator.motion import WalkParams

    return [(f.name, f.default) for f in fields(WalkParams)]


def _steps_params() -> list[tuple[str, object]]:
    from ..emulator.motion import StepsParams

    return [(f.name, f.default) for f in fields(StepsParams)]


def configure(parser: argparse.ArgumentParser) -> None:
    """``stringpose emulator VERB ...`` (stringpose/cli.py routes a verb here; without one it runs the emulator)."""
    sub = parser.add_subparsers(dest="action", required=True, metavar="COMMAND")
    configure_verbs(sub)


def configure_verbs(sub) -> None:
    """Add the command verbs to ``stringpose emulator``'s subparsers."""
    fmt = argparse.RawDescriptionHelpFormatter
    p = sub.add_parser(
        "move",
        formatter_class=fmt,
        help="move the emulated robot (the subject's mean head pose)",
        description="Move the emulated UR3, and with it the helmet, to a pose in the ring frame at "
        "finite speed (it settles after the move). A walk or step motion rides on top of it.\n\n"
        "payload: " + _help("move"),
    )
    for name in ("X_MM", "Y_MM", "Z_MM"):
        p.add_argument(name.lower(), type=_finite, metavar=name)
    for name in ("A_Z_DEG", "A_Y_DEG", "A_X_DEG"):
        p.add_argument(
            name.lower(), type=_finite, metavar=name, help="(radians with --rad)" if name == "A_Z_DEG" else None
        )
    p.add_argument("--rad", action="store_true", help="the three angles are radians, not degrees")
    p.add_argument("--speed-mm-s", type=_positive, help="translation speed (default: emulator.robot_speed_mm_s)")
    p.add_argument("--speed-deg-s", type=_positive, help="rotation speed (default: emulator.robot_speed_deg_s)")
    _common(p)

    p = sub.add_parser(
        "motion",
        formatter_class=fmt,
        help="choose the head motion: hold (still), walk, steps",
        description="Choose the emulated head's motion. hold (or still): no head motion, the helmet "
        "stays where the robot put it. walk: treadmill walking added to the robot's pose. steps: "
        "poses held hold_s, a smooth move between them. A parameter not given keeps its default "
        "(shown).\n\npayload: " + _help("motion"),
    )
    kinds = p.add_subparsers(dest="kind", required=True, metavar="KIND")
    for k in ("hold", "still"):
        _common(kinds.add_parser(k, help="no head motion" + (" (same as hold)" if k == "still" else "")))
    w = kinds.add_parser("walk", help="treadmill walking (emulator/motion.py WalkParams)")
    for name, default in _walk_params():
        w.add_argument(
            f"--{name.replace('_', '-')}", dest=f"p_{name}", type=_nonneg, metavar="V", help=f"default {default:g}"
        )
    _common(w)
    s = kinds.add_parser("steps", help="step motion: poses held, then a smooth move (StepsParams)")
    for name, default in _steps_params():
        s.add_argument(
            f"--{name.replace('_', '-')}",
            dest=f"p_{name}",
            metavar="V",
            type=int if isinstance(default, int) else _nonneg,
            help=f"default {default:g}",
        )
    _common(s)

    p = sub.add_parser(
        "replay",
        formatter_class=fmt,
        help="replay a recorded trajectory (CSV or .npy)",
        description="Replay absolute helmet poses from a file: rows t_s, x, y, z (mm), a_z, a_y, a_x "
        "(rad), comma or space separated, '#' comments and a header line skipped; .npy: an (N, 7) "
        "array. Linear interpolation, looped unless --once (then the last pose holds). The file "
        "is checked here; the emulator opens it by its absolute path (same machine) unless "
        "--inline sends the rows in the command.\n\npayload: " + _help("motion"),
    )
    p.add_argument("file", type=Path, metavar="FILE")
    p.add_argument("--once", action="store_true", help="play once and hold the last pose (default: loop)")
    p.add_argument(
        "--inline",
        action="store_true",
        help="send the rows in the command (an emulator on another machine, or in a container)",
    )
    _common(p)

    p = sub.add_parser(
        "fault",
        formatter_class=fmt,
        help="inject a fault (board replies, strings) or clear faults",
        description="Inject a fault into the emulated board's replies or its strings, or clear "
        "them. Several may be active at once; each is reported by `stringpose emulator state`."
        "\n\npayload: " + _help("fault"),
    )
    kinds = p.add_subparsers(dest="kind", required=True, metavar="KIND")
    f = kinds.add_parser("drop", help="replies lost")
    f.add_argument("--fraction", type=_fraction, help="share of replies (default 1)")
    f.add_argument("--notify", action="store_true", help="send the board's 'packet dropped' trailer instead")
    _common(f)
    f = kinds.add_parser("delay", help="replies late")
    f.add_argument("--delay-ms", type=_nonneg, required=True, help="how late (ms, up to 5000)")
    f.add_argument("--jitter-ms", type=_nonneg, help="plus uniform jitter (ms, default 0)")
    f.add_argument("--fraction", type=_fraction, help="share of replies (default 1)")
    _common(f)
    f = kinds.add_parser("corrupt", help="replies damaged")
    f.add_argument(
        "--mode",
        choices=("header", "truncate", "payload"),
        help="header (default): a field the host checks; truncate: 1-8 bytes cut; payload: one data bit "
        "flipped (undetectable by the protocol)",
    )
    f.add_argument("--fraction", type=_fraction, help="share of replies (default 1)")
    _common(f)
    f = kinds.add_parser("duplicate", help="replies sent twice")
    f.add_argument("--fraction", type=_fraction, help="share of replies (default 1)")
    _common(f)
    _common(kinds.add_parser("silent", help="the board stops answering"))
    f = kinds.add_parser("detach", help="a string comes off the helmet and reels in")
    f.add_argument("--leg", type=_leg, action="append", required=True, help="leg index 0..7, repeatable")
    f.add_argument("--speed-mm-s", type=_positive, help="reel-in speed (default 500 mm/s)")
    _common(f)
    f = kinds.add_parser("drift", help="a string moves on its own (on top of the pose) until cleared")
    f.add_argument("--leg", type=_leg, action="append", required=True, help="leg index 0..7, repeatable")
    f.add_argument("--speed-mm-s", type=float, help="its speed, either sign (default 50 mm/s)")
    _common(f)
    f = kinds.add_parser("glitch", help="counter jumps: random spikes, or one persistent slip")
    f.add_argument("--leg", type=_leg, action="append", help="leg index 0..7, repeatable (default: all)")
    f.add_argument("--jump-counts", type=int, help="the jump (counts, default 400)")
    g = f.add_mutually_exclusive_group()
    g.add_argument("--probability", type=_fraction, help="spike probability per read (default 0.01)")
    g.add_argument("--persistent", action="store_true", help="one slip that stays (the count is off from now on)")
    _common(f)
    f = kinds.add_parser("clear", help="clear one kind of fault, or all")
    f.add_argument("what", nargs="?", choices=FAULT_KINDS, help="the kind to clear (default: all)")
    f.add_argument("--leg", type=_leg, action="append", help="with detach or drift: only these legs (default: all)")
    _common(f)

    p = sub.add_parser(
        "state",
        formatter_class=fmt,
        help="the emulator's state: truth, motion, faults, robot, stats",
        description="payload: " + _help("state"),
    )
    _common(p)


def _help(verb: str) -> str:
    from ..emulator.app import COMMAND_HELP

    return COMMAND_HELP[verb]


def build_command(args: argparse.Namespace) -> tuple[str, dict]:
    """Parsed arguments -> (verb, payload). Raises CliError (code 2) for an argument no command can carry."""
    verb = args.action
    if verb == "move":
        ang = [args.a_z_deg, args.a_y_deg, args.a_x_deg]
        rad = ang if args.rad else [math.radians(a) for a in ang]
        if max(abs(a) for a in rad) > math.pi:
            raise CliError(f"move: an angle beyond 180 deg ({ang}{' rad' if args.rad else ' deg'})", code=2)
        payload: dict = {"pose": [args.x_mm, args.y_mm, args.z_mm, *rad]}
        if args.speed_mm_s is not None:
            payload["speed_mm_s"] = args.speed_mm_s
        if args.speed_deg_s is not None:
            payload["speed_deg_s"] = args.speed_deg_s
        return "move", payload
    if verb == "motion":
        kind = "hold" if args.kind == "still" else args.kind
        payload = {"kind": kind}
        if kind in ("walk", "steps"):
            names = [n for n, _ in (_walk_params() if kind == "walk" else _steps_params())]
            payload.update({n: getattr(args, f"p_{n}") for n in names if getattr(args, f"p_{n}") is not None})
        return "motion", payload
    if verb == "replay":
        return "motion", _replay_payload(args)
    if verb == "fault":
        return "fault", _fault_payload(args)
    if verb == "state":
        return "state", {}
    raise CliError(f"unknown emulator command {verb!r}; commands: {', '.join(VERBS)}", code=2)


def _replay_payload(args: argparse.Namespace) -> dict:
    from ..emulator.motion import ReplayMotion, table_from_file

    path = args.file.expanduser().resolve()
    try:
        table = table_from_file(path)
        ReplayMotion(table, loop=not args.once, source=str(path))  # the emulator's own checks, here first
    except ValueError as exc:
        raise CliError(f"replay: {exc}", code=2) from None
    payload: dict = {"kind": "replay", "loop": not args.once}
    if args.inline:
        payload["table"] = table.tolist()
    else:
        payload["file"] = str(path)
    return payload


def _fault_payload(args: argparse.Namespace) -> dict:
    kind = args.kind
    payload: dict = {"kind": kind}
    opt = {
        "drop": ("fraction",),
        "delay": ("delay_ms", "jitter_ms", "fraction"),
        "corrupt": ("mode", "fraction"),
        "duplicate": ("fraction",),
        "silent": (),
        "detach": ("speed_mm_s",),
        "glitch": ("jump_counts", "probability"),
        "drift": ("speed_mm_s",),
        "clear": (),
    }[kind]
    for name in opt:
        v = getattr(args, name)
        if v is not None:
            payload[name] = v
    if kind == "drop" and args.notify:
        payload["notify"] = True
    if kind == "glitch":
        if args.jump_counts is not None and not 1 <= abs(args.jump_counts) <= 1 << 22:
            raise CliError(f"fault glitch: --jump-counts must be a nonzero count, got {args.jump_counts}", code=2)
        if args.persistent:
            payload["persistent"] = True
    if kind in ("detach", "glitch", "drift", "clear") and getattr(args, "leg", None):
        if kind == "clear" and args.what not in ("detach", "drift"):
            raise CliError("fault clear: --leg goes with 'detach' or 'drift' (those strings only)", code=2)
        payload["legs"] = sorted(set(args.leg))
    if kind == "clear" and args.what is not None:
        payload["what"] = args.what
    return payload


# ---------------------------------------------------------------------------------------------------- the query
def query(rig: str, endpoints: list[str], mode: str, verb: str, payload: dict, timeout_s: float) -> dict:
    """One command -> the emulator's reply map (``ok`` true or false). CliError (code 3) when none answers."""
    import msgpack

    from stringpose_client.messages import Keys
    from stringpose_client.session import open_session

    key = f"{Keys(rig).emulator_cmd}/{verb}"
    body = msgpack.packb({"v": 1, **payload}, use_bin_type=True)
    try:
        session = open_session(mode, endpoints, [])
    except Exception as exc:  # zenoh.ZError: nothing listens there (client mode)
        raise CliError(
            f"cannot reach Zenoh at {', '.join(endpoints)} ({exc}); is `stringpose run` (or the "
            "emulator with --zenoh-listen, or a router) up there? --zenoh-connect EP",
            code=EXIT_NO_EMULATOR,
        ) from None
    try:
        deadline = time.monotonic() + timeout_s
        while True:
            left = max(0.1, deadline - time.monotonic())
            for r in session.get(key, payload=body, timeout=left):
                if r.ok is None:
                    continue
                return msgpack.unpackb(r.ok.payload.to_bytes(), raw=False)
            if time.monotonic() >= deadline:  # no queryable answered (not up yet, another rig id, elsewhere)
                raise CliError(
                    f"no emulator answered on {key} within {timeout_s:g} s (Zenoh {mode} to "
                    f"{', '.join(endpoints)}); is `stringpose emulator` running with Zenoh and rig id "
                    f"{rig!r}? (--rig, --zenoh-connect)",
                    code=EXIT_NO_EMULATOR,
                )
            time.sleep(0.05)
    finally:
        session.close()


# ---------------------------------------------------------------------------------------------------- output
def _deg(rad) -> str:
    return ", ".join(f"{math.degrees(a):.3f}" for a in rad)


def _mm(v) -> str:
    return ", ".join(f"{a:.3f}" for a in v)


def describe(verb: str, payload: dict, reply: dict) -> str:
    """One or a few lines for a person (the reply ``ok``)."""
    if verb == "move":
        t = reply.get("target", payload["pose"])
        return (
            f"moving to x,y,z [{_mm(t[:3])}] mm, a_z,a_y,a_x [{_deg(t[3:6])}] deg (ring frame); settled in "
            f"{reply.get('duration_s', float('nan')):.2f} s"
        )
    if verb == "motion":
        m = dict(reply.get("motion", {}))
        kind = m.pop("kind", payload.get("kind"))
        rest = ", ".join(
            f"{k} {v:g}" if isinstance(v, (int, float)) and not isinstance(v, bool) else f"{k} {v}"
            for k, v in m.items()
        )
        return f"motion: {kind}" + (f" ({rest})" if rest else "")
    if verb == "fault":
        f = reply.get("faults", {})
        active = f.get("active", {})
        parts = [f"{k} {json.dumps(v, sort_keys=True)}" for k, v in active.items()]
        if f.get("detached"):
            parts.append(f"detached legs {f['detached']}")
        if f.get("glitch"):
            parts.append(f"glitch {json.dumps(f['glitch'], sort_keys=True)}")
        return "faults active: " + ("; ".join(parts) if parts else "none")
    if verb == "state":
        tr = reply.get("truth", {})
        f = reply.get("faults", {})
        m = reply.get("motion", {})
        robot = reply.get("robot", {})
        pose = tr.get("pose", [float("nan")] * 6)
        lines = [
            f"rig {reply.get('rig')}: motion {m.get('kind')}, helmet x,y,z [{_mm(pose[:3])}] mm, "
            f"a_z,a_y,a_x [{_deg(pose[3:6])}] deg (ring frame, true)",
            f"robot settled {tr.get('robot_settled')}; faults active {sorted(f.get('active', {}))}, detached "
            f"{f.get('detached', [])}, glitch {f.get('glitch') or 'none'}",
        ]
        if robot.get("target"):
            tg = robot["target"]
            lines.append(
                f"robot target x,y,z [{_mm(tg[:3])}] mm, a_z,a_y,a_x [{_deg(tg[3:6])}] deg, "
                f"moves {robot.get('moves')}, settled {robot.get('settled')}"
            )
        return "\n".join(lines)
    return json.dumps(reply, sort_keys=True, default=str)


def main(args: argparse.Namespace) -> int:
    name = f"emulator {args.action}"
    try:
        verb, payload = build_command(args)
        settings = load_settings(args)
        reply = query(
            rig_of(args, settings), zenoh_endpoints(args, settings), args.zenoh_mode, verb, payload, args.timeout_s
        )
    except CliError as exc:
        if getattr(args, "json", False):
            print(json.dumps({"ok": False, "error": str(exc), "exit": exc.code}))
        print(f"stringpose {name}: {exc}", file=sys.stderr)
        return exc.code
    if args.json:
        print(json.dumps(reply, sort_keys=True, default=str))
    if not reply.get("ok"):
        print(
            f"stringpose {name}: the emulator refused it, nothing changed: {reply.get('error', reply)}", file=sys.stderr
        )
        return EXIT_REFUSED
    if not args.json:
        print(describe(verb, payload, reply))
    return 0
