"""The emulator process's core: the rig twin, the DQLA board on UDP, the emulated UR3, faults, commands, truth.

Everything runs on one asyncio loop (single-threaded state): the UDP endpoint answers each datagram as it
arrives; a 1 kHz tick (timerfd) advances the twin's knots, checks index crossings and publishes the ground
truth; Zenoh command queries (which arrive on Zenoh's threads) are handed to the loop and answered from there.

The UDP path is kept short: decode (fpga codec), interpolate six lengths, build the reply, send. The tick's
work (one pose evaluation, msgpack, one Zenoh put with congestion control DROP) takes tens of microseconds
and runs between datagrams, so a reply waits at most that long behind it; bench/udp.py measures the effect.

Commands (``handle_command(verb, payload) -> reply map``; on Zenoh: ``stringpose/<rig>/emulator/cmd/<verb>``):
see ``COMMAND_HELP``.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from ..config import Settings, load_geometry
from ..rig.errors import error_profile
from ..rig.model import RigModel
from . import board_reply
from .board import DqlaBoard
from .endpoint import BoardEndpoint, bind_udp
from .faults import KINDS as REPLY_FAULTS
from .faults import ReplyFaults
from .motion import HoldMotion, ReplayMotion, StepsMotion, StepsParams, WalkMotion, WalkParams, replay_from_file
from .robot import EmulatedUR3
from .scanner import EmulatedScanner, ScannerModel
from .ticker import PeriodicTicker
from .twin import RigTwin

WIRE_VERSION = 1

COMMAND_HELP = {
    "move": "{pose: [x,y,z mm, a_z,a_y,a_x rad] (ring frame), speed_mm_s?, speed_deg_s?} -> {duration_s, target}",
    "motion": "{kind: hold|walk|steps|replay, walk params (step_hz, bob_mm, ...)? | steps params (hold_s=6, "
              "ramp_s=0.4, step_mm=4, step_deg=2, count=8, seed=0)? | file?|table?, loop?=true} -> {motion}",
    "gesture": "{kind: homing, speed_mm_s?=30, hold_s?=0.2, margin_mm?=3, sequential?=false, legs?} -> "
               "{duration_s, low_mm}",
    "fault": "{kind: drop {fraction?=1, notify?} | delay {delay_ms, jitter_ms?=0, fraction?=1} | corrupt {mode?="
             "header|truncate|payload, fraction?=1} | duplicate {fraction?=1} | silent | detach {leg|legs, "
             "speed_mm_s?=500} | glitch {leg?|legs?, jump_counts?=400, probability?=0.01 | persistent: true} | "
             "drift {leg|legs, speed_mm_s?=50 (the string moving on its own, either sign)} | "
             "clear {what?: one kind (all if absent), leg?|legs? (detach, drift)}} -> {faults}",
    "robot_pose": "{} -> {pose_robot_frame, settled}",
    "state": "{} -> everything (truth, board, robot, faults, stats)",
    "power_cycle": "{down_ms?=0} -> board reset: counters restart at 0 at the current lengths",
}

# the keys each command (and each fault kind) takes besides kind and v: anything else is refused, so a misspelt
# parameter is an error rather than a default (``fault drop {fractoin: 0.01}`` would otherwise drop every reply)
MOVE_KEYS = frozenset({"pose", "speed_mm_s", "speed_deg_s"})
FAULT_KEYS = {
    "drop": frozenset({"fraction", "notify"}),
    "delay": frozenset({"delay_ms", "jitter_ms", "fraction"}),
    "corrupt": frozenset({"mode", "fraction"}),
    "duplicate": frozenset({"fraction"}),
    "silent": frozenset(),
    "detach": frozenset({"leg", "legs", "speed_mm_s"}),
    "glitch": frozenset({"leg", "legs", "jump_counts", "probability", "persistent"}),
    "drift": frozenset({"leg", "legs", "speed_mm_s"}),
    "clear": frozenset({"what", "fault", "leg", "legs"}),
}


def _check_keys(what: str, params: dict, known: frozenset) -> None:
    unknown = sorted(str(k) for k in params if k not in known)
    if unknown:
        raise CommandError(f"{what}: unknown parameter(s) {unknown}; it takes {sorted(known) or 'none'}")



class CommandError(ValueError):
    """A command with a bad payload; the message says what was wrong and what to do."""


def _num(payload: dict, key: str, default: float | None, lo: float, hi: float, what: str) -> float | None:
    v = payload.get(key, default)
    if v is None:
        return None
    try:
        v = float(v)
    except (TypeError, ValueError):
        raise CommandError(f"{what}: {key} must be a number, got {v!r}") from None
    if not (math.isfinite(v) and lo <= v <= hi):
        raise CommandError(f"{what}: {key} must be in [{lo:g}, {hi:g}], got {v}")
    return v


def _legs(payload: dict, what: str, default_all: bool = True, n: int = 6) -> list[int]:
    """The strings a command names (0-based, leg order) on a rig of ``n`` strings."""
    top = n - 1
    if "leg" in payload and "legs" in payload:
        raise CommandError(f"{what}: give either leg or legs, not both")
    if "leg" in payload:
        raw = [payload["leg"]]
    elif "legs" in payload and payload["legs"] is not None:
        raw = payload["legs"]
        if not isinstance(raw, (list, tuple)):
            raise CommandError(f"{what}: legs must be a list of leg indices 0..{top}, got {raw!r}")
    elif default_all:
        return list(range(n))
    else:
        raise CommandError(f"{what}: which string? give leg (0..{top}, leg order) or legs: [...]")
    out = []
    for v in raw:
        if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= top:
            raise CommandError(f"{what}: leg {v!r} is not a leg index 0..{top} (leg order, 0-based)")
        out.append(v)
    return sorted(set(out))


def _true_geometry(path, n_strings: int):
    """The twin's geometry file -> Geometry; ValueError unless it has as many strings as board.channels maps."""
    geometry = load_geometry(path)
    if geometry.n_legs != n_strings:
        raise ValueError(f"emulator.true_geometry {path} has {geometry.n_legs} strings; board.channels: {n_strings}")
    return geometry


class Emulator:
    """State and behaviour of one emulated rig (board + twin + robot + faults)."""

    def __init__(self, settings: Settings, *, seed: int | None = None, clock_ns=time.monotonic_ns) -> None:
        cfg = settings.emulator
        self.settings = settings
        self.rig_id = settings.rig.id
        self.seed = cfg.seed if seed is None else seed
        self.clock_ns = clock_ns
        self.n = len(settings.board.channels)  # six strings, or seven or eight on the DQLA's spare channels
        geometry = _true_geometry(cfg.true_geometry, self.n)
        enc = dataclasses.replace(settings.rig.encoder.to_spec(), index_halfwidth_counts=cfg.index_halfwidth_counts)
        # the profile's systematic sources; the robot noise is the configured one (the UR3 below draws its own)
        errors = error_profile(cfg.error_profile).replace(robot_noise_mm=cfg.robot_error_mm, robot_noise_deg=0.02)
        self.rig = RigModel(geometry, encoder=enc, noise_mm=cfg.noise_mm, errors=errors, seed=self.seed)
        now = clock_ns()
        self.robot = EmulatedUR3(cfg.robot_registration_pose, error_mm=cfg.robot_error_mm,
                                 error_rad=self.rig.robot_error_rad, speed_mm_s=cfg.robot_speed_mm_s,
                                 speed_deg_s=cfg.robot_speed_deg_s, settle_s=cfg.robot_settle_s,
                                 # the robot reaches no further than the core's workspace: a pose outside it may
                                 # have another solution inside, which no check could tell (core.acquisition)
                                 max_translation_mm=settings.core.max_translation_mm,
                                 max_rotation_deg=settings.core.max_rotation_deg,
                                 seed=self.seed + 11, report_errors=errors)
        self.twin = RigTwin(self.rig, self.robot, epoch_ns=now)
        self.board = DqlaBoard(self.twin, enc, channels=settings.board.channels, directions=settings.board.directions,
                               board_id=cfg.board_id, node=cfg.node, noise_mm=cfg.noise_mm,
                               has_index_latch=cfg.index_latch, ip_address=cfg.host
                               if _is_ipv4(cfg.host) else "127.0.0.1", seed=self.seed + 3, clock_ns=clock_ns)
        self.scanner = _attach_scanner(self.board, cfg.scanner)  # None unless emulator.scanner.enabled
        self.faults = ReplyFaults(seed=self.seed + 5)
        self.glitch: dict[str, Any] = {}
        self.down_until_ns = 0
        self.loop: asyncio.AbstractEventLoop | None = None
        self.endpoint: BoardEndpoint | None = None
        self.ticker: PeriodicTicker | None = None
        self.publish = None  # callable(bytes) set by the Zenoh link
        self.truth_seq = 0
        self.tick_cost_ns_max = 0
        self.tick_cost_ns_sum = 0
        if cfg.motion == "walk":
            self.twin.set_motion(WalkMotion(WalkParams.from_dict(dict(cfg.walk))), now)
        elif cfg.motion == "replay":
            if cfg.replay_file is None:
                raise ValueError("emulator motion 'replay' needs emulator.replay_file (a CSV or .npy of t_s + pose)")
            self.twin.set_motion(replay_from_file(cfg.replay_file, loop=cfg.replay_loop), now)

    # ---------------------------------------------------------------- lifecycle
    async def start(self, host: str, port: int, tick_hz: float = 1000.0) -> tuple[str, int]:
        board_reply.warm_up()  # the compiled reply ready before the first datagram
        self.loop = asyncio.get_running_loop()
        sock = bind_udp(host, port)
        self.ticker = PeriodicTicker(int(1e9 / tick_hz), self._on_tick, clock_ns=self.clock_ns)
        self.ticker.start()
        proto = BoardEndpoint(self)
        # the socket read by the loop's reader itself (emulator/endpoint.py)
        proto.serve(sock, self.loop, tick_fd=self.ticker.fileno())
        self.endpoint = proto
        return sock.getsockname()[:2]

    def stop(self) -> None:
        if self.ticker is not None:
            self.ticker.stop()
        if self.endpoint is not None:
            self.endpoint.close()

    # ---------------------------------------------------------------- the tick
    def _on_tick(self, t_mono_ns: int, expirations: int) -> None:
        t0 = time.perf_counter_ns()
        try:
            t_k, pose_k, L_k = self.twin.tick(t_mono_ns)
            if self.publish is not None:
                self.publish(msgpack.packb(self.truth(t_k, pose_k, L_k), use_bin_type=True))
            else:
                self.board.update_latches(t_mono_ns)
        except Exception as exc:  # the tick must go on
            if self.endpoint is not None:
                self.endpoint.stats.internal_errors += 1
                self.endpoint.stats.last_error = f"tick: {type(exc).__name__}: {exc}"
        dt = time.perf_counter_ns() - t0
        self.tick_cost_ns_sum += dt
        if dt > self.tick_cost_ns_max:
            self.tick_cost_ns_max = dt

    def truth(self, t_mono_ns: int, pose: tuple[float, ...] | None = None,
              lengths: list[float] | None = None) -> dict[str, Any]:
        """The ground truth now (the truth message's fields); also brings the index latches up to date.

        pose: true helmet pose T_B_H [t_mm, euler_zyx_rad]; raw_lengths_mm: true string lengths as the encoders
        measure them (geometric - dL, no noise); robot_pose: what the UR3 reports, expressed in the ring frame
        (with its error); positions_exact: noiseless board counter positions (unwrapped counts)."""
        twin = self.twin
        board = self.board
        t_s = twin.t_s(t_mono_ns)
        L = twin.lengths_now(t_mono_ns) if lengths is None else lengths
        if pose is None:
            pose = twin.pose_at(t_s)
        exact = [L[i] * k[0] for i, k in enumerate(board._leg_consts)]
        board.update_latches(t_mono_ns, exact)
        strings = twin.strings
        self.truth_seq += 1
        return {
            "v": WIRE_VERSION,
            "seq": self.truth_seq,
            "t_ns": time.time_ns(),
            "t_mono_ns": t_mono_ns,
            "board_ticks": board.board_ticks(t_mono_ns),
            "pose": list(pose),
            "raw_lengths_mm": L,
            "robot_pose": list(self.robot.reported_pose_ring_frame(t_s)),
            "robot_settled": self.robot.settled_at(t_s),
            "positions_exact": board.positions_exact(t_mono_ns, exact),
            "motion": twin.motion.kind,
            "gesture_active": strings.gesture_active(t_s),
            "detached": strings.detached() if strings.any_override() else [],
        }

    def truth_bytes(self, t_mono_ns: int) -> bytes:
        return msgpack.packb(self.truth(t_mono_ns), use_bin_type=True)

    # ---------------------------------------------------------------- commands
    def handle_command(self, verb: str, payload: dict) -> dict[str, Any]:
        """One command -> reply map {"ok": bool, "error"?: str, ...}. Never raises."""
        fn = getattr(self, f"cmd_{verb}", None)
        if fn is None:
            return {"ok": False, "error": f"unknown emulator command {verb!r}; commands: {sorted(COMMAND_HELP)}"}
        if not isinstance(payload, dict):
            return {"ok": False, "error": f"{verb}: payload must be a msgpack map, got {type(payload).__name__}"}
        try:
            out = fn(payload)
        except (CommandError, ValueError) as exc:
            return {"ok": False, "error": str(exc)}
        except Exception as exc:  # a bug: report it, keep running
            return {"ok": False, "error": f"{verb}: internal error {type(exc).__name__}: {exc}"}
        return {"ok": True, **out}

    def _now(self) -> tuple[int, float]:
        t = self.clock_ns()
        return t, self.twin.t_s(t)

    def cmd_move(self, p: dict) -> dict:
        if "pose" not in p:
            raise CommandError("move: pose [x, y, z mm, a_z, a_y, a_x rad] (ring frame) is required")
        _check_keys("move", {k: v for k, v in p.items() if k != "v"}, MOVE_KEYS)
        t, ts = self._now()
        self.board.update_latches(t)
        speed = _num(p, "speed_mm_s", None, 1e-6, 500.0, "move")
        wspeed = _num(p, "speed_deg_s", None, 1e-6, 180.0, "move")
        duration = self.robot.move_to(p["pose"], ts, speed, wspeed)
        self.twin.invalidate()
        return {"duration_s": duration, "target": list(self.robot.target)}

    def cmd_motion(self, p: dict) -> dict:
        kind = p.get("kind")
        t, _ = self._now()
        self.board.update_latches(t)
        params = {k: v for k, v in p.items() if k not in ("kind", "v")}
        if kind == "hold":
            m = HoldMotion()
        elif kind == "walk":
            m = WalkMotion(WalkParams.from_dict(params.get("params", params)))
        elif kind == "steps":
            m = StepsMotion(StepsParams.from_dict(params.get("params", params)))
        elif kind == "replay":
            loop = bool(params.get("loop", True))
            if "file" in params:
                m = replay_from_file(Path(str(params["file"])), loop=loop)
            elif "table" in params:
                m = ReplayMotion(np.asarray(params["table"], dtype=float), loop=loop, source="inline table")
            else:
                raise CommandError("motion replay: give file (CSV or .npy path) or table ([[t_s, x, y, z, a_z, a_y, "
                                   "a_x], ...])")
        else:
            raise CommandError(f"motion: kind must be hold, walk, steps or replay, got {kind!r}")
        self.twin.set_motion(m, t)
        return {"motion": m.describe()}

    def cmd_gesture(self, p: dict) -> dict:
        kind = p.get("kind", "homing")
        if kind != "homing":
            raise CommandError(f"gesture: kind must be 'homing', got {kind!r}")
        t, ts = self._now()
        self.board.update_latches(t)
        speed = _num(p, "speed_mm_s", 30.0, 0.1, 1000.0, "gesture")
        hold = _num(p, "hold_s", 0.2, 0.0, 10.0, "gesture")
        margin = _num(p, "margin_mm", 3.0, 0.5, 10.0, "gesture")
        legs = _legs(p, "gesture", n=self.n)
        first = self.rig.encoder.first_index_mm
        low = [max(self.twin.strings.min_len_mm + 0.5, first[i] - margin) for i in range(self.n)]
        current = self.twin.pose_raw_lengths(self.twin.pose_at(ts))
        duration = self.twin.strings.start_homing(ts, current, low, speed_mm_s=speed, hold_s=hold,
                                                  sequential=bool(p.get("sequential", False)), legs=legs)
        self.twin.invalidate()
        return {"duration_s": duration, "low_mm": [low[i] for i in range(self.n)], "legs": legs}

    def cmd_fault(self, p: dict) -> dict:
        kind = p.get("kind")
        params = {k: v for k, v in p.items() if k not in ("kind", "v")}
        if kind in FAULT_KEYS:
            _check_keys(f"fault {kind}", params, FAULT_KEYS[kind])
        t, ts = self._now()
        self.board.update_latches(t)
        if kind in REPLY_FAULTS:
            self.faults.set(kind, params)
        elif kind == "detach":
            legs = _legs(params, "fault detach", default_all=False, n=self.n)
            speed = _num(params, "speed_mm_s", 500.0, 1.0, 5000.0, "fault detach")
            now_len = self.twin.lengths_now(t)
            for i in legs:
                self.twin.strings.detach(ts, i, now_len[i], speed)
            self.twin.invalidate()
        elif kind == "glitch":
            legs = _legs(params, "fault glitch", n=self.n)
            jump = params.get("jump_counts", 400)
            if isinstance(jump, bool) or not isinstance(jump, int) or not 1 <= abs(jump) <= 1 << 22:
                raise CommandError(f"fault glitch: jump_counts must be a nonzero integer count, got {jump!r}")
            if params.get("persistent", False):
                self.board.slip(tuple(legs), jump)
            else:
                prob = _num(params, "probability", 0.01, 0.0, 1.0, "fault glitch")
                self.board.spike_probability = prob or 0.0
                self.board.spike_jump = abs(jump)
                self.board.spike_legs = tuple(legs)
                self.glitch = {"legs": legs, "jump_counts": abs(jump), "probability": prob}
        elif kind == "drift":
            self._fault_drift(params, ts)
        elif kind == "clear":
            what = params.get("what", params.get("fault"))
            if what is not None and what not in (*REPLY_FAULTS, "detach", "glitch", "drift"):
                raise CommandError(f"fault clear: what must be one of {[*REPLY_FAULTS, 'detach', 'glitch', 'drift']} "
                                   f"or absent (all), got {what!r}")  # fmt: skip
            if what in (None, *REPLY_FAULTS):
                self.faults.clear(what)
            if what in (None, "detach", "drift"):
                legs = _legs(params, "fault clear", n=self.n) if what is not None else list(range(self.n))
                for i in legs:
                    if what in (None, "detach"):
                        self.twin.strings.reattach(ts, i)
                    if what in (None, "drift"):
                        self.twin.strings.clear_drift(i)
                self.twin.invalidate()
            if what in (None, "glitch"):
                self.board.spike_probability = 0.0
                self.glitch = {}
        else:
            raise CommandError(f"fault: kind must be one of {[*REPLY_FAULTS, 'detach', 'glitch', 'drift', 'clear']}, "
                               f"got {kind!r}")  # fmt: skip
        return {"faults": self.faults_state()}

    def _fault_drift(self, params: dict, ts: float) -> None:
        """A string moving on its own at speed_mm_s (either sign, up to 500 mm/s) from now, on top of the pose."""
        legs = _legs(params, "fault drift", default_all=False, n=self.n)
        speed = _num(params, "speed_mm_s", 50.0, -500.0, 500.0, "fault drift")
        if not speed:
            raise CommandError("fault drift: speed_mm_s must not be 0 (clear the fault to stop it)")
        for i in legs:
            self.twin.strings.drift(ts, i, speed)
        self.twin.invalidate()

    def faults_state(self) -> dict:
        return {**self.faults.describe(), "detached": self.twin.strings.detached(),
                "drifting": self.twin.strings.drifting(), "glitch": dict(self.glitch)}  # fmt: skip

    def cmd_robot_pose(self, p: dict) -> dict:
        _, ts = self._now()
        return {"pose_robot_frame": list(self.robot.reported_pose_robot_frame(ts)),
                "settled": self.robot.settled_at(ts)}

    def cmd_power_cycle(self, p: dict) -> dict:
        down = _num(p, "down_ms", 0.0, 0.0, 60_000.0, "power_cycle") or 0.0
        t, _ = self._now()
        self.board.update_latches(t)
        self.board.power_on(t)
        self.down_until_ns = t + int(down * 1e6)
        return {"power_cycles": self.board.power_cycles, "origin_abs_counts": list(self.board.origin)}

    def cmd_state(self, p: dict) -> dict:
        t, ts = self._now()
        ep = self.endpoint
        tk = self.ticker
        return {
            "rig": self.rig_id,
            "truth": self.truth(t),
            "board": self.board.describe(t),
            "robot": self.robot.describe(ts),
            "motion": self.twin.motion.describe(),
            "faults": self.faults_state(),
            "udp": {} if ep is None else {**{k: v for k, v in vars(ep.stats).items() if k != "extra"},
                                          "handling_delay_max_us": ep.arrivals.max_delay_ns / 1e3,
                                          "handled_late_over_1ms": ep.arrivals.late},
            "tick": {} if tk is None else {"kind": tk.kind, "ticks": tk.ticks, "missed": tk.missed,
                                           "cost_us_max": self.tick_cost_ns_max / 1e3,
                                           "cost_us_mean": self.tick_cost_ns_sum / max(tk.ticks, 1) / 1e3},
            # absolute_count = leg count (board count x direction) + offset  (the homing contract), where the
            # absolute count is floor(length x counts_per_mm); a down-counting encoder's cells are one lower
            "true_homing_offsets_counts": [self.board.origin[i] if self.board.directions[i] > 0
                                           else -self.board.origin[i] - 1 for i in range(self.n)],
            "commands": COMMAND_HELP,
        }


def _attach_scanner(board: DqlaBoard, cfg) -> EmulatedScanner | None:
    """The emulated scanner wired to ``board``: its gating input on output ``cfg.gate_output``, its TTL into home
    input ``cfg.ttl_input``; its tags appended to ``cfg.tags_file`` as they come (flushed each), the rising edges
    of its TTL to ``cfg.ttl_file`` as they pass (the board's reads of the input move its clock on)."""
    if not cfg.enabled:
        return None
    model = ScannerModel(offset_s=cfg.offset_s, drift_ppm=cfg.drift_ppm, tag_loss=cfg.tag_loss,
                         tag_jitter_us=cfg.tag_jitter_us, extra_tag_hz=cfg.extra_tag_hz, seed=cfg.seed)
    sink = None
    if cfg.tags_file is not None:
        f = open(cfg.tags_file, "w", buffering=1)  # noqa: SIM115 - lives as long as the emulator
        f.write("t_ms\n")

        def sink(t_s: float) -> None:
            f.write(f"{t_s * 1e3:.4f}\n")

    ttl_sink = None
    if cfg.ttl_file is not None:
        tf = open(cfg.ttl_file, "w", buffering=1)  # noqa: SIM115 - lives as long as the emulator
        tf.write("t_ms\n")

        def ttl_sink(t_s: float) -> None:
            tf.write(f"{t_s * 1e3:.4f}\n")

    scanner = EmulatedScanner(model, on_tag=sink, on_ttl=ttl_sink)

    def on_edge(t_ns: int, line: int, level: bool) -> None:
        if line == cfg.gate_output:
            scanner.gate_edge(board.board_ticks(t_ns) / 49.152e6, level)

    board.dio.edge_listeners.append(on_edge)
    bit = 1 << cfg.ttl_input
    board.dio.inputs = lambda t_ns: bit if scanner.ttl_level(board.board_ticks(t_ns) / 49.152e6) else 0
    return scanner


def _is_ipv4(host: str) -> bool:
    import ipaddress

    try:
        return isinstance(ipaddress.ip_address(host), ipaddress.IPv4Address)
    except ValueError:
        return False
