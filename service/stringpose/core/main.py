"""``stringpose core``: the real-time core process (1 kHz board reads, FK, poses on Zenoh).

    stringpose core [--config FILE] [--rig ID] [--board-host H] [--board-port P] [--rate-hz HZ]
                    [--zenoh-mode peer|client] [--zenoh-listen EP ...] [--zenoh-connect EP ...]
                    [--calibration GEOMETRY.yaml [--calibration-id ID]] [--homing-offsets C1,...,C6]
                    [--publish-counts] [--realtime-priority N] [--cpu-affinity 0,1]
                    [--stats-file F.json] [--duration S] [--log-level info]

Zenoh: peer mode listening on ``zenoh.listen`` (default tcp/127.0.0.1:7447) unless told otherwise; in client
mode (a router) it listens nowhere and connects to ``--zenoh-connect``. Calibration: ``--calibration`` loads a
geometry YAML (like config/geometry-published-calibration.yaml) as the active calibration; without it the designed
geometry (paper Table 1) is active and every sample is flagged UNCALIBRATED. The control plane activates others at
run time (``cmd/activate_calibration``). ``--homing-offsets`` starts homed (tests, benchmarks; normally the control
plane sends the offsets with ``cmd/homing``).
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import signal
import sys
from pathlib import Path

log = logging.getLogger("stringpose.core")


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, help="YAML config file (default: built-in defaults)")
    p.add_argument("--rig", help="rig id for the Zenoh keys (default: rig.id)")
    p.add_argument("--board-host", help="board address (default: board.host, 127.0.0.1)")
    p.add_argument("--board-port", type=int, help="board UDP port (default: board.port, 1394)")
    p.add_argument("--rate-hz", type=float, help="tick rate (default: core.rate_hz, 1000)")
    p.add_argument("--zenoh-mode", choices=("peer", "client"), help="Zenoh mode (default: zenoh.mode, peer)")
    p.add_argument("--zenoh-listen", nargs="*", metavar="EP", default=None, help="Zenoh endpoints to listen on")
    p.add_argument("--zenoh-connect", nargs="*", metavar="EP", default=None, help="Zenoh endpoints to connect to")
    p.add_argument("--calibration", type=Path, help="geometry YAML to use as the active calibration")
    p.add_argument("--calibration-id", help="id of that calibration (default: its name)")
    p.add_argument("--homing-offsets", help="six integer offsets (counts), comma-separated: start homed")
    p.add_argument("--publish-counts", action="store_true", default=None, help="raw counts on /counts every tick")
    p.add_argument("--realtime-priority", type=int, help="SCHED_FIFO priority of the loop thread, if permitted")
    p.add_argument("--cpu-affinity", help="CPUs for the loop thread, comma-separated, if permitted")
    p.add_argument("--stats-file", type=Path, help="write whole-run loop statistics (JSON) here at exit")
    p.add_argument("--duration", type=float, help="stop after this many seconds (benchmarks)")
    p.add_argument(
        "--loop",
        choices=("auto", "asyncio", "uvloop"),
        default="auto",
        help="event loop (auto: asyncio; uvloop rounds timers to whole ms, so a board read timeout inside a "
        "sub-ms tick would fire at once or a whole ms late)",
    )
    p.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"))


def _active_calibration_from_store(settings, limits, n_strings: int = 6):
    """The calibration store's active calibration for this rig (``core.calibration_store``), or None.

    A restarted core thus resumes with the calibration the control plane activated last, instead of publishing
    designed-geometry poses until the control plane re-sends it. A damaged store is reported and the designed
    geometry used (every sample then says UNCALIBRATED).
    """
    from ..calibration.store import load_active_geometry
    from .acquisition import ActiveCalibration
    from .commands import check_geometry

    try:
        found = load_active_geometry(settings.core.calibration_store, settings.rig.id)
        if found is None:
            return None
        cal_id, geometry = found
        check_geometry(geometry, limits.min_length_mm, limits.max_length_mm, n_strings)
    except Exception as exc:  # noqa: BLE001 - any damage: say so, fall back to the designed geometry
        log.error(
            "calibration store %s: the active calibration is not usable (%s); starting with the designed geometry",
            settings.core.calibration_store,
            exc,
        )
        return None
    log.info("active calibration %s from the store %s", cal_id, settings.core.calibration_store)
    return ActiveCalibration.from_geometry(cal_id, geometry.with_name(cal_id), uncalibrated=cal_id == "designed")


def _int_list(text: str, n: int | None, what: str) -> list[int]:
    try:
        vals = [int(v) for v in text.replace(" ", "").split(",") if v != ""]
    except ValueError:
        raise SystemExit(f"stringpose core: {what} must be comma-separated integers, got {text!r}") from None
    if n is not None and len(vals) != n:
        raise SystemExit(f"stringpose core: {what} needs {n} integers, got {len(vals)} ({text!r})")
    return vals


def settings_from_args(args: argparse.Namespace):
    """The config tree with the command line's overrides applied (validated again as a whole)."""
    from ..config import Settings, load_settings

    s = load_settings(args.config)
    d = s.model_dump()
    if args.rig:
        d["rig"]["id"] = args.rig
    if args.board_host:
        d["board"]["host"] = args.board_host
    if args.board_port is not None:
        d["board"]["port"] = args.board_port
    if args.rate_hz is not None:
        d["core"]["rate_hz"] = args.rate_hz
    if args.publish_counts:
        d["core"]["publish_counts"] = True
    if args.realtime_priority is not None:
        d["core"]["realtime_priority"] = args.realtime_priority
    if args.cpu_affinity:
        d["core"]["cpu_affinity"] = _int_list(args.cpu_affinity, None, "--cpu-affinity")
    if args.zenoh_mode:
        d["zenoh"]["mode"] = args.zenoh_mode
    if args.zenoh_listen is not None:
        d["zenoh"]["listen"] = list(args.zenoh_listen)
    if args.zenoh_connect is not None:
        d["zenoh"]["connect"] = list(args.zenoh_connect)
    try:
        return Settings.model_validate(d)
    except ValueError as exc:
        raise SystemExit(f"stringpose core: invalid settings: {exc}") from None


def zenoh_endpoints(settings) -> tuple[str, list[str], list[str]]:
    """(mode, connect, listen): a client listens nowhere; a peer listens on zenoh.listen."""
    z = settings.zenoh
    if z.mode == "client":
        if not z.connect:
            raise SystemExit(
                "stringpose core: zenoh mode 'client' needs a router to connect to: give --zenoh-connect EP "
                "(e.g. tcp/127.0.0.1:7447) or zenoh.connect in the config"
            )
        return "client", list(z.connect), []
    return "peer", list(z.connect), list(z.listen)


# Poses go out with priority REAL_TIME, express (no batching) and congestion control DROP: a stalled subscriber
# must never stall the loop. Zenoh drops a sample only when its priority's transmit queue stays full for
# wait_before_drop (1 ms); with express every sample is one batch and the default queue holds 2, so a 2 ms
# stall of the transmit thread on a busy host already drops samples. 16 batches (the most zenoh allows) ride
# out such stalls.
REAL_TIME_TX_QUEUE_BATCHES = 16  # zenoh allows at most 16
SWITCH_INTERVAL_S = 5e-5


def open_core_session(mode: str, connect: list[str], listen: list[str], config_file=None):
    """The core's Zenoh session: stringpose_client.session's config (multicast scouting off) + a deeper
    REAL_TIME transmit queue."""
    import zenoh

    from stringpose_client.session import zenoh_config

    conf = zenoh_config(mode, connect, listen, config_file)
    conf.insert_json5("transport/link/tx/queue/size/real_time", str(REAL_TIME_TX_QUEUE_BATCHES))
    return zenoh.open(conf)


def _limits(settings, period_ns: int):
    """The per-tick checks' limits from the settings (rig.encoder, core)."""
    import numpy as np

    from .acquisition import Limits

    core = settings.core
    enc = settings.rig.encoder
    return Limits(
        counts_per_mm=enc.counts_per_mm,
        min_length_mm=enc.min_length_mm,
        max_length_mm=enc.max_length_mm,
        max_length_rate_mm_s=core.max_length_rate_mm_s,
        max_length_accel_m_s2=core.max_length_accel_m_s2,
        max_translation_mm=core.max_translation_mm,
        max_rotation_rad=float(np.radians(core.max_rotation_deg)),
        min_jacobian_sigma=core.min_jacobian_sigma,
        max_speed_mm_s=core.max_speed_mm_s,
        max_angular_speed_rad_s=float(np.radians(core.max_angular_speed_deg_s)),
        late_threshold_ns=period_ns // 2,
        blind_gap_ms=core.blind_gap_ms,
        hold_min_ms=core.hold_min_ms,
        reel_speed_mm_s=core.reel_speed_mm_s,
        hold_carry_ms=core.hold_carry_ms,
        hold_release_accel_m_s2=core.hold_release_accel_m_s2,
    )


def _calibration(settings, args: argparse.Namespace, limits, designed):
    """The calibration to start with: ``--calibration``, else the store's active one, else the designed geometry."""
    from ..config import load_geometry
    from .acquisition import ActiveCalibration
    from .commands import CommandError, check_geometry

    if args.calibration:
        try:
            geometry = load_geometry(args.calibration)
            check_geometry(geometry, limits.min_length_mm, limits.max_length_mm, designed.n_legs)
        except (ValueError, CommandError) as exc:
            raise SystemExit(f"stringpose core: calibration {args.calibration} is not usable: {exc}") from None
        cal_id = args.calibration_id or geometry.name
        return ActiveCalibration.from_geometry(cal_id, geometry.with_name(cal_id), uncalibrated=False)
    return _active_calibration_from_store(settings, limits, designed.n_legs) or ActiveCalibration.from_geometry(
        "designed", designed, uncalibrated=True
    )


def _options(settings, args: argparse.Namespace, timing):
    from .runtime import CoreOptions

    core = settings.core
    b = settings.board
    return CoreOptions(
        rig=settings.rig.id,
        rate_hz=core.rate_hz,
        status_rate_hz=core.status_rate_hz,
        publish_counts=core.publish_counts,
        range_mm=settings.rig.encoder.range_mm,
        outage_unhome_ms=core.outage_unhome_ms,
        unverified_outage_unhome_ms=core.unverified_outage_unhome_ms,
        timing=timing,
        identify_retries=b.retries,
        realtime_priority=core.realtime_priority,
        cpu_affinity=core.cpu_affinity,
        stats_file=args.stats_file,
        duration_s=args.duration,
        config_snapshot=settings.model_dump(mode="json"),
        homing_extra_reads=core.homing_extra_reads,
        index_spacing_counts=settings.rig.encoder.index_spacing_counts,
        history_samples=core.pose_history_samples,
        sync_out=core.sync_out if core.sync_out.enabled else None,
        sync_out_node=(b.nodes or [b.node])[0],
        sync_in=core.sync_in if core.sync_in.enabled else None,
    )


def build(settings, args: argparse.Namespace):
    """(acquisition, board, options, designed geometry) from the settings (no I/O besides reading files)."""
    from ..config import load_geometry
    from ..fpga import block_kernel
    from ..fpga.client import BoardClient
    from ..fpga.timing import BoardTiming
    from ..kinematics.ik import lengths_from_pose
    from ..kinematics.pose import NOMINAL_POSE
    from . import reply_tick
    from .acquisition import Acquisition, warm_up

    core = settings.core
    period_ns = int(round(1e9 / core.rate_hz))
    designed = load_geometry(settings.rig.designed_geometry).with_name("designed")
    n_strings = len(settings.board.channels)
    if designed.n_legs != n_strings:
        raise SystemExit(f"stringpose core: rig.designed_geometry {settings.rig.designed_geometry} has "
                         f"{designed.n_legs} strings but board.channels maps {n_strings}")  # fmt: skip
    limits = _limits(settings, period_ns)
    cal = _calibration(settings, args, limits, designed)
    if cal.fk is not None:
        cal.fk.solve(lengths_from_pose(NOMINAL_POSE, cal.geometry))  # load the compiled FK before the loop starts
    warm_up(cal.geometry if n_strings > 6 else None)
    block_kernel.warm_up()  # the board client's compiled decode and unwrap, too
    if n_strings == 6:
        # the one call from a reply's bytes to the sample's (six strings), here too so that an image's build step
        # (tools/compile_kernels.py) fills numba's cache with it; Core.run then only loads it
        reply_tick.warm_up()
    offsets = _int_list(args.homing_offsets, n_strings, "--homing-offsets") if args.homing_offsets else None
    acq = Acquisition(cal, limits, offsets_counts=offsets, period_ns=period_ns)
    # The hot path gets one attempt per tick with a timeout inside the tick; identify uses the configured ones.
    b = settings.board
    timing = BoardTiming.for_loop(b.timeout_ms, period_ns)
    board = BoardClient.from_config(
        b, timeout_ms=timing.read_timeout_ms, retries=0, reset_silence_ms=core.outage_unhome_ms
    )
    return acq, board, _options(settings, args, timing), designed


def main(args: argparse.Namespace) -> int:
    logging.basicConfig(
        level=getattr(logging, args.log_level.upper()),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    settings = settings_from_args(args)
    mode, connect, listen = zenoh_endpoints(settings)
    acq, board, opts, designed = build(settings, args)
    # Other threads (Zenoh callbacks, the command worker validating a calibration) must hand the GIL back fast:
    # the loop thread releases it at every syscall of a tick and would otherwise wait a whole interval each time.
    sys.setswitchinterval(SWITCH_INTERVAL_S)

    from .runtime import Core

    session = open_core_session(mode, connect, listen, settings.zenoh.config_file)
    log.info(
        "zenoh %s connect=%s listen=%s; board %s:%d; calibration %s",
        mode,
        connect,
        listen,
        settings.board.host,
        settings.board.port,
        acq.calibration.id,
    )
    core = Core(acq, board, session, opts, designed)

    async def run() -> int:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, core.stop)
        return await core.run()

    runner = asyncio.run
    if args.loop == "uvloop":
        try:
            import uvloop

            runner = uvloop.run
        except ImportError:
            raise SystemExit(
                "stringpose core: --loop uvloop but uvloop is not installed (pip install uvloop)"
            ) from None
    log.info("event loop: %s", "uvloop" if runner is not asyncio.run else "asyncio")
    try:
        rc = runner(run())
    finally:
        try:
            session.close()
        except Exception:  # closing must not hide the real exit status
            log.exception("closing the Zenoh session")
    log.info("core stopped")
    return rc


if __name__ == "__main__":  # python -m stringpose.core.main (same as `stringpose core`)
    _p = argparse.ArgumentParser(prog="stringpose core")
    configure(_p)
    sys.exit(main(_p.parse_args()))
