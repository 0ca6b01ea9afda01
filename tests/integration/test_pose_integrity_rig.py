"""Pose integrity on the emulated rig (the FK may land on the platform's other solution): a VALID pose is never the
platform's other solution.

The platform has a singular configuration near +14 deg pitch (a_y, Table 2 geometry); past it, an FK solve seeded
from the nominal pose converges to another real solution of the same six lengths (1.9 mm off at 15 deg). Here the
emulated UR3 turns the helmet slowly (``SPEED_DEG_S``) to the edge of the core's workspace (15 deg) and back, about
each Euler angle and about two at once, and at every target the board falls silent three times for 80 ms -- so
that the core has to find the pose again from scratch where another solution lies close by.

Processes (real, on free loopback ports): ``stringpose emulator`` (motion ``hold``: the helmet is where the robot
holds it; true geometry paper Table 2) and ``stringpose core`` (calibrated with that same geometry, homed with the
emulator's true offsets, the default workspace); in the test process a PoseSubscriber and a subscriber to the
emulator's truth. Checked for every motion, sample by sample (tests/support/faultkit.py):

* NO valid sample is more than 0.5 mm / 0.2 deg from the truth (faultkit's bounds and its dating of samples);
* nearly every valid sample could be judged (matched to the truth, and not "unjudged");
* ``valid`` agrees with the flags; the core keeps running; away from the singular region (every angle within
  5 deg) the readings give valid samples (a core that refused everything would pass the first check); after the
  last silence, at nominal, it is valid again. (Read failures -- the silences, a loaded host's background timeouts
  -- are left out of these two: they are invalid whatever the core decides.)

Per motion the samples, the valid fraction (overall and per degree of the driving angle: "along the way"), the
count of each flag and the largest error of a valid sample go to a JSON report and a markdown table
(``STRINGPOSE_INTEGRITY_REPORT``, default ``<tmp>/pose-integrity-report.json`` and ``.md`` next to it), printed at
the end (``pytest -s``).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import numpy as np
import pytest
import yaml

from stringpose.config import PUBLISHED_CALIBRATION_FILE
from stringpose_client.messages import Flags, Keys, decode_status, encode_map
from stringpose_client.subscriber import PoseSubscriber
from tests.support.faultkit import (
    BOUND_DEG,
    BOUND_MM,
    READ_FAILED,
    SampleRecorder,
    TruthRecorder,
    check_against_truth,
    flags_text,
    inconsistent_validity,
    now_ns,
    recovered_at,
)
from tests.support.processes import free_tcp_port, free_udp_port, spawn, stringpose_cmd, wait_until

pytestmark = pytest.mark.integration

NOT_JUDGED = READ_FAILED | int(Flags.AFTER_GAP)

RIG = "integrity"
KEYS = Keys(RIG)
# The issue measured at 4 deg/s: the module takes ~2.3 min at that speed (a slow host may set up to 8 deg/s)
SPEED_DEG_S = float(os.environ.get("STRINGPOSE_INTEGRITY_SPEED_DEG_S", "4"))
SILENCE_S = 0.08
SILENCES_PER_TARGET = 3
SILENCE_GAP_S = 0.25  # between two silences (and after the last): time to find the pose again
# the flags the report counts by name (AMBIGUOUS came with the uniqueness rule: absent from an older client, counted
# as 0)
REPORTED_FLAGS = ("AMBIGUOUS", "NEAR_SINGULAR", "SEED_RESET", "BOARD_TIMEOUT", "OUT_OF_WORKSPACE")
CORE_COUNTERS = ("samples", "valid", "seed_resets", "searches", "ambiguous", "resolved_by_continuity",
                 "near_singular", "out_of_workspace", "fk_failures", "board_timeouts", "late")  # fmt: skip
# every angle within this: one solution in the workspace for every motion here (a second one appears from ~9.5 deg
# a_y alone, ~6.5 deg a_z = a_y), so the core must give valid samples there
NEAR_NOMINAL_DEG = 5.0


@dataclass(frozen=True)
class Motion:
    name: str
    targets: tuple[tuple[float, float, float], ...]  # (a_z, a_y, a_x) deg, visited in turn from nominal
    axis: int  # the Euler angle (0 a_z, 1 a_y, 2 a_x) the along-the-way profile is binned by
    note: str = ""


MOTIONS = [
    Motion("pitch a_y to +15, 0, -15, 0 deg", ((0, 15, 0), (0, 0, 0), (0, -15, 0), (0, 0, 0)), 1,
           note="the singular configuration is near +14 deg a_y: past it the nominal-seeded solve lands on the "
                "other solution (1.9 mm off at 15 deg)"),
    Motion("a_z (turn) to +15, 0, -15, 0 deg", ((15, 0, 0), (0, 0, 0), (-15, 0, 0), (0, 0, 0)), 0),
    Motion("a_x (tilt) to +15, 0, -15, 0 deg", ((0, 0, 15), (0, 0, 0), (0, 0, -15), (0, 0, 0)), 2),
    Motion("combined a_z 10, a_y 10 deg and back", ((10, 10, 0), (0, 0, 0)), 1),
]  # fmt: skip


def _flag(name: str) -> int:
    f = getattr(Flags, name, None)
    return int(f) if f is not None else 0


@dataclass
class IntegrityRig:
    tmp: Path
    stack: contextlib.ExitStack
    results: list[dict] = field(default_factory=list)

    def start(self) -> None:
        self.udp = free_udp_port()
        self.ep = f"tcp/127.0.0.1:{free_tcp_port()}"
        cfg = self.tmp / "core.yaml"
        # the default workspace (core.max_translation_mm / max_rotation_deg): what is under test; the loop thread
        # SCHED_FIFO where permitted, as deployed and as in the fault campaign
        cfg.write_text(
            yaml.safe_dump(
                {
                    "rig": {"id": RIG},
                    "board": {"port": self.udp},
                    "zenoh": {"listen": [self.ep]},
                    "core": {"realtime_priority": 20},
                }
            )
        )
        self.core = self.stack.enter_context(spawn(stringpose_cmd(
            "core", "--config", str(cfg), "--calibration", str(PUBLISHED_CALIBRATION_FILE),
            "--calibration-id", "table2"), self.tmp, "core"))  # fmt: skip
        self.emulator = self.stack.enter_context(spawn(stringpose_cmd(
            "emulator", "--port", str(self.udp), "--rig", RIG, "--zenoh-connect", self.ep, "--motion", "hold",
            "--seed", "13"), self.tmp, "emulator"))  # fmt: skip
        self.samples = SampleRecorder()
        self.sub = PoseSubscriber(RIG, [self.ep], on_sample=self.samples, stale_after_ms=50, open_timeout_s=30)
        self.stack.callback(self.sub.close)
        self.truth = TruthRecorder(self.sub.session, KEYS.emulator_truth)
        self.stack.callback(self.truth.close)
        self.status = None
        st_sub = self.sub.session.declare_subscriber(KEYS.status, self._on_status)
        self.stack.callback(st_sub.undeclare)
        wait_until(lambda: self.sub.latest() is not None, 60, "first pose sample", self.core)
        wait_until(lambda: self.status is not None and self.status.board_link == "ok", 30, "board identified",
                   self.core)  # fmt: skip
        wait_until(lambda: self.truth.count > 0, 30, "the emulator's truth on Zenoh", self.emulator)
        self.core_pid = self.core.pid
        self.home()

    def _on_status(self, zs) -> None:
        with contextlib.suppress(Exception):
            self.status = decode_status(zs.payload.to_bytes())

    def call(self, key: str, payload: dict | None = None, timeout_s: float = 5.0) -> dict:
        replies = list(self.sub.session.get(key, payload=encode_map(payload or {}), timeout=timeout_s))
        oks = [r.ok for r in replies if r.ok is not None]
        assert oks, f"no reply from {key}"
        return msgpack.unpackb(oks[0].payload.to_bytes())

    def emu(self, verb: str, payload: dict | None = None) -> dict:
        r = self.call(f"{KEYS.emulator_cmd}/{verb}", payload)
        assert r.get("ok"), r
        return r

    def home(self) -> None:
        offsets = self.emu("state")["true_homing_offsets_counts"]
        for _ in range(5):  # a refusal ending "-- retry" is transient (the board did not answer in time): retry
            r = self.call(KEYS.cmd_homing, {"action": "set_offsets", "offsets_counts": offsets})
            if r["ok"] or not str(r.get("error", "")).endswith("-- retry"):
                break
            time.sleep(0.2)
        assert r["ok"] and r["homed"], r

    def core_counters(self) -> dict:
        return self.call(KEYS.cmd_counters, {"latches": False}).get("counters", {})

    def move(self, angles_deg: tuple[float, float, float], speed_deg_s: float) -> None:
        """Turn the helmet to ``angles_deg`` (a_z, a_y, a_x) at the nominal position; return once settled."""
        pose = [0.0, 0.0, 0.0, *(math.radians(a) for a in angles_deg)]
        r = self.emu("move", {"pose": pose, "speed_deg_s": speed_deg_s, "speed_mm_s": 50.0})
        time.sleep(r["duration_s"])
        wait_until(lambda: self.emu("state")["robot"]["settled"], 5, f"the robot settled at {angles_deg}")

    def at_nominal(self) -> None:
        """Back at the nominal pose with valid samples (after a motion that failed half-way, too)."""
        if any(abs(v) > 1e-9 for v in self.emu("state")["robot"]["target"]):
            self.move((0.0, 0.0, 0.0), 15.0)
        c = self.call(KEYS.cmd_counters)
        if c["length_jump_latched"] or not c["homed"]:
            self.home()
        wait_until(lambda: self.sub.latest().valid, 30, "valid samples at the nominal pose", self.core)

    def silences(self) -> list[tuple[int, int]]:
        out = []
        for _ in range(SILENCES_PER_TARGET):
            t0 = now_ns()
            self.emu("fault", {"kind": "silent"})
            time.sleep(SILENCE_S)
            self.emu("fault", {"kind": "clear", "what": "silent"})
            out.append((t0, now_ns()))
            time.sleep(SILENCE_GAP_S)
        return out


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("integrity")
    with contextlib.ExitStack() as stack:
        r = IntegrityRig(tmp, stack)
        r.start()
        yield r


def flag_counts(samples) -> dict:
    out = {name: sum(1 for s in samples if s.flags & _flag(name)) for name in REPORTED_FLAGS}
    other = {}
    for f in Flags:
        if f.value and f.name not in REPORTED_FLAGS:
            n = sum(1 for s in samples if s.flags & f.value)
            if n:
                other[f.name] = n
    out["other"] = other
    # SEED_RESET on a valid sample: the pose came from a fresh solve (the uniqueness search) and was accepted
    out["valid_with_SEED_RESET"] = sum(1 for s in samples if s.valid and s.flags & _flag("SEED_RESET"))
    return out


def profile(samples, angles_deg: np.ndarray, axis: int) -> list[dict]:
    """Valid fraction per degree of the driving angle (the truth at each sample's time): along the way. Also of the
    readings alone (read failures left out: the silences, a loaded host's background timeouts)."""
    a = angles_deg[:, axis]
    known = ~np.isnan(a)
    bins = np.floor(np.where(known, a, 0.0) + 0.5).astype(int)  # nearest degree
    valid = np.array([s.valid for s in samples], dtype=bool)
    flags = np.array([s.flags for s in samples], dtype=np.int64)
    reading = (flags & READ_FAILED) == 0
    out = []
    for b in np.unique(bins[known]).tolist():
        sel = known & (bins == b)
        n_read = int((sel & reading).sum())
        out.append({"deg": b, "samples": int(sel.sum()), "valid_fraction": round(float(valid[sel].mean()), 4),
                    "valid_fraction_of_readings": round(float(valid[sel & reading].sum() / max(n_read, 1)), 4),
                    "flags": flags_text(int(np.bitwise_or.reduce(flags[sel])))})  # fmt: skip
    return out


def run_motion(rig: IntegrityRig, m: Motion) -> dict:
    rig.at_nominal()
    before = rig.core_counters()
    rig.samples.take()
    rig.truth.take()
    rig.samples.active = rig.truth.active = True
    t_start = now_ns()
    marks = []  # (what, ms from the start)
    silences: list[tuple[int, int]] = []
    try:
        time.sleep(0.3)
        for target in m.targets:
            rig.move(target, SPEED_DEG_S)
            marks.append((f"at {target}", round((now_ns() - t_start) / 1e6)))
            silences += rig.silences()
        time.sleep(0.2)
    finally:
        rig.samples.active = rig.truth.active = False
    t_end = now_ns()
    samples = sorted(rig.samples.take(), key=lambda s: s.seq)
    truth = rig.truth.take()
    after = rig.core_counters()

    t_eval = time.monotonic()
    check = check_against_truth(samples, truth)
    t_at = np.array([s.t_mono_ns for s in samples], dtype=np.int64)
    truth_at = truth.pose_at(t_at, max_gap_ns=50_000_000)  # the truth near each sample (profile, dump)
    angles = np.degrees(truth_at[:, 3:6])
    near = np.all(np.abs(np.nan_to_num(angles, nan=90.0)) <= NEAR_NOMINAL_DEG, axis=1)
    near_nominal = [s for s, u in zip(samples, near, strict=True) if u]
    beyond = [s for s, a in zip(samples, angles[:, m.axis], strict=True) if abs(a) > 14.0]
    valid = [s for s in samples if s.valid]
    # the core's own decisions: samples with a reading (a read that failed -- a silence, or a loaded host's
    # background timeouts -- is invalid whatever the core does)
    # readings the uniqueness rule judged: not failed reads, nor samples held after a blind gap (AFTER_GAP: a
    # loaded host's gaps hold 3 samples each, whatever the pose)
    read_near = [s for s in near_nominal if not s.flags & NOT_JUDGED]
    last_clear = silences[-1][1] if silences else t_start
    after_last = [s for s in samples if s.t_mono_ns >= last_clear and not s.flags & NOT_JUDGED]
    first_valid = next((s for s in after_last if s.valid), None)
    rec = recovered_at(samples, last_clear)
    result = {
        "motion": m.name,
        "targets_deg": [list(t) for t in m.targets],
        "speed_deg_s": SPEED_DEG_S,
        "silences": f"{SILENCES_PER_TARGET} x {SILENCE_S * 1e3:.0f} ms at each target",
        "duration_s": round((t_end - t_start) / 1e9, 1),
        "samples": len(samples),
        "valid": len(valid),
        "valid_fraction": round(len(valid) / max(len(samples), 1), 4),
        "valid_fraction_of_readings": round(len(valid) / max(sum(not s.flags & READ_FAILED for s in samples), 1), 4),
        "valid_fraction_within_5_deg": round(sum(s.valid for s in near_nominal) / max(len(near_nominal), 1), 4),
        "valid_fraction_of_readings_within_5_deg": round(sum(s.valid for s in read_near) / max(len(read_near), 1), 4),
        "valid_fraction_beyond_14_deg": round(sum(s.valid for s in beyond) / len(beyond), 4) if beyond else None,
        "samples_beyond_14_deg": len(beyond),
        "flags": flag_counts(samples),
        "max_error_valid_mm": check.summary()["max_mm"],
        "max_error_valid_deg": check.summary()["max_deg"],
        "truth": check.summary(),
        "core_counters": {k: after.get(k, 0) - before.get(k, 0) for k in CORE_COUNTERS if k in after},
        # after the last silence (at nominal): the first valid sample; the first run of 50 (faultkit.recovered_at)
        "first_valid_ms_after_last_silence": round((first_valid.t_mono_ns - last_clear) / 1e6, 1)
        if first_valid
        else None,
        "recover_ms_after_last_silence": round((rec.t_mono_ns - last_clear) / 1e6, 1) if rec else None,
        "marks_ms": marks,
        "profile": profile(samples, angles, m.axis),
        "evaluation_s": round(time.monotonic() - t_eval, 1),
        "note": m.note,
    }
    earlier = [r for r in rig.results if r["motion"] == m.name]
    for r in earlier:  # a rerun replaces the failed attempt (kept, for the report, under "earlier_attempts")
        rig.results.remove(r)
    result["earlier_attempts"] = [{k: r[k] for k in ("truth", "valid_fraction", "flags")} for r in earlier]
    rig.results.append(result)
    if check.violations or os.environ.get("STRINGPOSE_INTEGRITY_DUMP"):  # the evidence: every sample, for analysis
        dump = rig.tmp / f"{'violations' if check.violations else 'samples'}-{len(rig.results):02d}.jsonl"
        with dump.open("w") as f:
            f.write(json.dumps({"t_start": t_start, "silences": silences, "marks_ms": marks}) + "\n")
            for smp, tp in zip(samples, truth_at.tolist(), strict=True):
                row = [smp.seq, smp.t_mono_ns, smp.board_ticks, smp.flags, smp.valid, smp.pos_mm, smp.euler_zyx_rad]
                f.write(json.dumps([*row, smp.lengths_mm, tp]) + "\n")
        result["dump"] = str(dump)

    # ---- the checks
    assert rig.core.alive() and rig.core.pid == rig.core_pid, f"the core died or restarted:\n{rig.core.log()[-3000:]}"
    assert not inconsistent_validity(samples), inconsistent_validity(samples)[:5]
    assert not check.violations, (
        f"{m.name}: {len(check.violations)} VALID samples differ from the truth by more than {BOUND_MM} mm / "
        f"{BOUND_DEG} deg, e.g. (seq, mm, deg, flags) "
        f"{[(q, round(e, 3), round(d, 3), flags_text(f)) for q, e, d, f in check.violations[:5]]}; max "
        f"{max(v[1] for v in check.violations):.3f} mm; flags {result['flags']}"
    )
    # every valid sample judged, but for a few a starved host's truth could not date (faultkit's conventions)
    assert check.n_unmatched <= max(20, 0.02 * check.n_valid), check.summary()
    assert check.n_unjudged <= max(10, 0.005 * check.n_valid), check.summary()
    # not vacuous: near nominal, where the pose is the only solution in the workspace, the core gives it for (nearly)
    # every reading; and after the last silence, at nominal, it is valid again
    frac = result["valid_fraction_of_readings_within_5_deg"]
    assert read_near and frac >= 0.95, f"{m.name}: near nominal only {frac:.1%} of the readings gave a valid pose"
    assert first_valid is not None, f"{m.name}: no valid sample after the last silence at the nominal pose"
    n_after = sum(s.valid for s in after_last)
    assert n_after >= 0.9 * len(after_last), f"{m.name}: {n_after} of {len(after_last)} readings valid at the end"
    return result


@pytest.mark.timeout(240)  # ~35 s of motion; a loaded host's start-up comes on top for the first
@pytest.mark.parametrize("motion", MOTIONS, ids=[m.name for m in MOTIONS])
def test_turned_past_the_singular_region(rig, motion):
    run_motion(rig, motion)


def test_report(rig):
    """Writes the report (JSON and markdown) and prints the table (run with -s to see it)."""
    assert rig.results, "no motion ran"
    out = os.environ.get("STRINGPOSE_INTEGRITY_REPORT")
    path = Path(out) if out else rig.tmp / "pose-integrity-report.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    report = {"bound": {"mm": BOUND_MM, "deg": BOUND_DEG}, "speed_deg_s": SPEED_DEG_S, "motions": rig.results}
    path.write_text(json.dumps(report, indent=1))
    md = format_markdown(rig.results)
    path.with_suffix(".md").write_text(md + "\n")
    print(f"\npose integrity report: {path} (and {path.with_suffix('.md').name})")
    print(md)
    assert all(r["truth"]["violations"] == 0 for r in rig.results)


def format_markdown(results: list[dict]) -> str:
    cols = ["motion", "samples", "valid %", "valid % of readings", "valid % > 14 deg", *REPORTED_FLAGS,
            "other flags", "max err mm (valid)", "violations"]  # fmt: skip
    lines = [f"Bound {BOUND_MM} mm / {BOUND_DEG} deg; {SPEED_DEG_S:g} deg/s; "
             f"{SILENCES_PER_TARGET} x {SILENCE_S * 1e3:.0f} ms board silences at each target.", "",
             "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]  # fmt: skip
    for r in results:
        fl = r["flags"]
        b = r["valid_fraction_beyond_14_deg"]
        mx = r["max_error_valid_mm"]
        row = [r["motion"], str(r["samples"]), f"{100 * r['valid_fraction']:.1f}",
               f"{100 * r['valid_fraction_of_readings']:.1f}",
               "-" if b is None else f"{100 * b:.1f}", *(str(fl[n]) for n in REPORTED_FLAGS),
               ", ".join(f"{k} {v}" for k, v in fl["other"].items()) or "-",
               "-" if mx is None else f"{mx:.3f}", str(r["truth"]["violations"])]  # fmt: skip
        lines.append("| " + " | ".join(row) + " |")
    lines.append("")
    lines.append("Valid fraction of the readings along the way (per degree of the driving angle, %):")
    for r in results:
        prof = " ".join(f"{p['deg']:+d}:{100 * p['valid_fraction_of_readings']:.0f}" for p in r["profile"])
        lines.append(f"- {r['motion']}: {prof}")
    return "\n".join(lines)
