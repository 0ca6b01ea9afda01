"""A robot controller that follows the helmet's pose and stops the moment the pose stream goes stale.

    ./scripts/demo                       # in one terminal: the emulated rig, homed and calibrated
    .venv/bin/python examples/robot_controller.py [--zenoh-connect tcp/127.0.0.1:7447] [--duration 30]

What it shows (the client side of coarse motion compensation):
* ``PoseSubscriber.latest_valid()`` returns a pose only while the stream is fresh: never an old pose passed
  off as new. Each control cycle (125 Hz, UR RTDE's rate on a CB3) commands a velocity proportional to the
  helmet's offset from the nominal pose, clipped; or zero when there is no fresh valid pose.
* the staleness watchdog (``stale_after_ms``) calls ``on_stale`` from its own thread when no valid sample arrived
  for that long, or at once when the core's liveliness token disappears: the controller commands zero velocity
  right there, without waiting for its next cycle.

The robot here is a stand-in (``VelocityRobot``) that prints what it is told; replace ``speed``/``stop`` with your
robot's velocity interface (e.g. ur_rtde's ``speedL``/``speedStop``). Only stringpose_client is needed.
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time

from stringpose_client.messages import Flags, PoseSample
from stringpose_client.subscriber import PoseSubscriber, StaleEvent

ZERO = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


class VelocityRobot:
    """Stand-in for a robot's Cartesian velocity interface: [vx, vy, vz mm/s, wz, wy, wx rad/s] in the ring frame."""

    def __init__(self, verbose: bool = False) -> None:
        self.lock = threading.Lock()  # the control loop and the watchdog both command through it
        self.command = ZERO
        self.commands = 0
        self.stops = 0
        self.verbose = verbose

    def speed(self, v: tuple[float, ...]) -> None:
        self.command = tuple(v)
        self.commands += 1
        if self.verbose:
            print("speed " + " ".join(f"{c:+.3f}" for c in v), flush=True)

    def stop(self) -> None:
        if self.command != ZERO:
            self.stops += 1
        self.command = ZERO
        self.commands += 1


def velocity_from_pose(s: PoseSample, gain_per_s: float, max_mm_s: float, max_rad_s: float) -> tuple[float, ...]:
    """Proportional velocity that moves the ring with the helmet: gain * offset from nominal, clipped.

    s.pos_mm (3,) mm and s.euler_zyx_rad (3,) rad, helmet in ring frame -> (6,) [mm/s (3), rad/s (3)]."""
    v = [gain_per_s * c for c in s.pos_mm]
    n = math.sqrt(sum(c * c for c in v))
    if n > max_mm_s:
        v = [c * max_mm_s / n for c in v]
    w = [max(-max_rad_s, min(max_rad_s, gain_per_s * a)) for a in s.euler_zyx_rad]
    return (*v, *w)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rig", default="rig1")
    p.add_argument("--zenoh-connect", action="append", metavar="EP", help="core or router (tcp/127.0.0.1:7447)")
    p.add_argument("--stale-ms", type=float, default=20.0, help="stop when no valid pose for this long (20 ms)")
    p.add_argument("--rate-hz", type=float, default=125.0, help="control rate (125 Hz)")
    p.add_argument("--gain", type=float, default=2.0, help="proportional gain, 1/s (2)")
    p.add_argument("--max-mm-s", type=float, default=20.0, help="translation speed limit (20 mm/s)")
    p.add_argument("--max-deg-s", type=float, default=10.0, help="rotation speed limit (10 deg/s)")
    p.add_argument("--duration", type=float, help="stop after this many seconds (default: Ctrl-C)")
    p.add_argument("--verbose", action="store_true", help="print every velocity command")
    args = p.parse_args(argv)

    robot = VelocityRobot(args.verbose)
    events: list[str] = []

    def on_stale(ev: StaleEvent) -> None:  # watchdog thread: stop now, not at the next cycle
        with robot.lock:
            robot.stop()
        flags = "" if ev.last is None else f", last flags {Flags(ev.last.flags)!r}"
        age = "never valid" if ev.age_ms is None else f"last valid {ev.age_ms:.0f} ms ago"
        msg = f"STOP (watchdog: {ev.reason}, {age}{flags}): commanded zero velocity"
        events.append(msg)
        print(msg, flush=True)

    def on_fresh(s: PoseSample) -> None:
        print(f"FRESH: valid poses again (seq {s.seq}); following", flush=True)

    connect = args.zenoh_connect or ["tcp/127.0.0.1:7447"]
    try:
        sub = PoseSubscriber(args.rig, connect, stale_after_ms=args.stale_ms, on_stale=on_stale, on_fresh=on_fresh)
    except ConnectionError as exc:
        print(f"robot_controller: {exc}", file=sys.stderr)
        return 1
    period = 1.0 / args.rate_hz
    max_rad_s = math.radians(args.max_deg_s)
    t_end = None if args.duration is None else time.monotonic() + args.duration
    next_t = time.monotonic()
    last_print = 0.0
    cycles = following = 0
    print(f"robot_controller: following rig {args.rig!r} on {', '.join(connect)} at {args.rate_hz:g} Hz; "
          f"watchdog {args.stale_ms:g} ms", flush=True)
    try:
        while t_end is None or time.monotonic() < t_end:
            with robot.lock:
                s = sub.latest_valid()  # None when stale: never an old pose passed off as fresh
                if s is None:
                    robot.stop()
                else:
                    robot.speed(velocity_from_pose(s, args.gain, args.max_mm_s, max_rad_s))
                    following += 1
            cycles += 1
            now = time.monotonic()
            if now - last_print >= 1.0:
                v = robot.command
                state = "following" if s is not None else "stopped (no fresh valid pose)"
                print(f"{state}: v = [{v[0]:+6.2f} {v[1]:+6.2f} {v[2]:+6.2f}] mm/s  "
                      f"[{math.degrees(v[3]):+5.2f} {math.degrees(v[4]):+5.2f} {math.degrees(v[5]):+5.2f}] deg/s"
                      + ("" if s is None else f"  (pose seq {s.seq})"), flush=True)
                last_print = now
            next_t += period
            time.sleep(max(0.0, next_t - time.monotonic()))
            if next_t < time.monotonic() - 10 * period:  # fell far behind (machine busy): resynchronize
                next_t = time.monotonic()
    except KeyboardInterrupt:
        pass
    finally:
        with robot.lock:
            robot.stop()
        st = sub.stats
        sub.close()
    print(f"robot_controller: done; {cycles} cycles, {following} following, {robot.stops} stops, "
          f"{st['stale_events']} stale events, final command zero: {robot.command == ZERO}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
