"""Fault campaign: every fault the emulator can inject, against the real core, judged sample by sample against
the emulator's ground truth.

Processes (real, on free loopback ports): ``stringpose emulator`` (walking subject, true geometry paper Table 2)
and ``stringpose core`` (calibrated with that same geometry, homed with the emulator's true offsets); in the test
process a PoseSubscriber and a subscriber to ``stringpose/<rig>/emulator/truth``. The core runs with
``core.outage_unhome_ms = 2000`` so that a 1 s silence is an outage it rides out; a silence longer than that is
a case of its own (homing is dropped: the board may have been power-cycled).

For each case: 0.3 s calm, the fault for its duration, clear, (re-home when the fault latches by design), until
the samples are valid again, 0.3 s tail. A case with a ``pose_deg`` holds the helmet still (motion ``hold``) and has
the robot turn it there before the fault and back to nominal after it (then the walk resumes). Checked for every case:

* the core keeps running (same pid) and recovers -- by itself, or, for a fault that makes the string readings
  untrustworthy until the encoders are homed again (a slip, a detached string, a silence past the threshold),
  after re-homing, while every sample until then is invalid;
* ``valid`` agrees with the flags (valid iff no invalidating flag) on every sample;
* the fault shows as the right flag: for reply faults every injected fault (counted by the emulator) is a sample
  carrying the expected flag; invalid samples without an expected flag stay at background level;
* NO valid sample differs from the ground truth by more than 0.5 mm / 0.2 deg (tests/support/faultkit.py says why).

Per case the samples affected, time to detect and time to recover go to a JSON report (``STRINGPOSE_FAULT_REPORT``
or ``<tmp>/fault-report.json``) and a table printed at the end (``pytest -s``). docs/reliability.md summarizes.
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
from stringpose_client.messages import INVALIDATING_FLAGS, Flags, Keys, decode_status, encode_map
from stringpose_client.subscriber import PoseSubscriber
from tests.support.faultkit import (
    BOUND_DEG,
    BOUND_MM,
    SampleRecorder,
    TruthRecorder,
    check_against_truth,
    first_at_or_after,
    flags_text,
    inconsistent_validity,
    ms,
    now_ns,
    recovered_at,
)
from tests.support.processes import free_tcp_port, free_udp_port, spawn, stringpose_cmd, wait_until

pytestmark = pytest.mark.integration

RIG = "faults"
KEYS = Keys(RIG)
OUTAGE_UNHOME_MS = 2000.0
F = Flags
READ_FAILURE = F.BOARD_TIMEOUT | F.BOARD_ERROR
INVALIDATING = int(INVALIDATING_FLAGS)
STRING_FAULT = F.LENGTH_JUMP | F.LENGTH_OUT_OF_RANGE | F.OUT_OF_WORKSPACE | F.FK_NOT_CONVERGED
# what FK makes of lengths that are wrong: on a sample whose readings are flagged wrong (LENGTH_JUMP,
# LENGTH_OUT_OF_RANGE), these follow from that flag and are explained by it
FK_RESULT = F.FK_NOT_CONVERGED | F.OUT_OF_WORKSPACE | F.NEAR_SINGULAR | F.AMBIGUOUS
BAD_READING = F.LENGTH_JUMP | F.LENGTH_OUT_OF_RANGE


def _unexplained_bits(flags: int, explained: int) -> int:
    """The invalidating flags of a sample that neither the fault nor a bad reading it caused explain."""
    bits = flags & INVALIDATING & ~explained
    if flags & BAD_READING & explained:
        bits &= ~int(FK_RESULT)
    return bits


@dataclass(frozen=True)
class Case:
    name: str
    fault: dict | None  # emulator fault command (None: calm run)
    duration_s: float
    expect: int = 0  # flags the fault must show as (0: none expected)
    counter: str | None = None  # emulator fault counter: each count is one sample carrying ``expect``
    every_sample: bool = False  # every sample while the fault is on carries ``expect``
    rehome: bool = False  # the fault latches by design until the encoders are homed again
    rehome_if_latched: bool = False  # re-home only if the core reports a latched jump after clear
    allowed: int = 0  # further flags the fault may cause by design (e.g. NOT_HOMED once homing is dropped)
    settle_s: float = 0.4  # after clear, before re-homing (a detached string is being let out again meanwhile)
    every_share: float = 1.0  # with every_sample: share of the samples under the fault that must be flagged
    counter_share: float = 1.0  # share of ``counter`` that must show as flagged samples (two spikes in one read: one)
    latches: bool = True  # with rehome: every sample between clear and re-homing must be invalid
    verb: str = "fault"  # the emulator command that injects it ("power_cycle": nothing to clear afterwards)
    known_bug: str = ""  # a case that fails because of a known, reported bug: xfail(strict) until it is fixed
    # the robot turns the helmet to these Euler angles (a_z, a_y, a_x) deg, still (motion hold), at turn_deg_s before
    # the fault, and back to nominal after clear (recovery counted from clear: the way back is part of it)
    pose_deg: tuple[float, float, float] | None = None
    turn_deg_s: float = 10.0
    note: str = ""


CASES = [
    Case("calm (no fault)", None, 1.5, note="baseline: background rate of invalid samples and the calm error"),
    Case("replies dropped 1 %", {"kind": "drop", "fraction": 0.01}, 2.0, F.BOARD_TIMEOUT, "dropped"),
    Case("replies dropped 10 %", {"kind": "drop", "fraction": 0.10}, 1.5, F.BOARD_TIMEOUT, "dropped"),
    Case("dropped 10 % with the board's drop notice", {"kind": "drop", "fraction": 0.10, "notify": True}, 1.0,
         READ_FAILURE, "drop_notices"),
    Case("replies delayed 2 ms (read timeout 0.6 ms), 30 %", {"kind": "delay", "delay_ms": 2.0, "fraction": 0.3},
         1.5, F.BOARD_TIMEOUT, "delayed", counter_share=0.75,
         note="late replies must never be taken for a later tick's; a delayed reply that is already in the socket "
              "when a stalled loop wakes up is taken for its own read (not flagged: see the 3 ms case)"),
    Case("every reply delayed 3 ms for 0.5 s", {"kind": "delay", "delay_ms": 3.0, "fraction": 1.0}, 0.5,
         F.BOARD_TIMEOUT, every_sample=True, every_share=0.9,
         note="a reply already in the socket when a stalled loop wakes up is taken although past the 0.6 ms read "
              "timeout (its data is as old as the delay; the truth check dates it by the board clock)"),
    Case("replies corrupted (header) 10 %", {"kind": "corrupt", "mode": "header", "fraction": 0.1}, 1.0,
         READ_FAILURE, "corrupted"),
    Case("replies truncated 10 %", {"kind": "corrupt", "mode": "truncate", "fraction": 0.1}, 1.0, READ_FAILURE,
         "corrupted"),
    Case("one data bit flipped in 10 % of replies", {"kind": "corrupt", "mode": "payload", "fraction": 0.1}, 1.5,
         allowed=STRING_FAULT | F.BOARD_ERROR, rehome_if_latched=True, settle_s=0.3,
         note="invisible to the protocol (no reply CRC): the length-jump check catches a count bit, the host clock "
              "a timestamp bit (a discarded reply: BOARD_ERROR; it used to shift board_ticks for good); the truth "
              "check shows whether any wrong pose got through. A flipped high count bit is a one-reading spike: as "
              "in the glitch case, a host stall over the release window right after it keeps the latch until "
              "re-homing"),
    Case("one data bit flipped in every reply for 1 s, re-homed", {"kind": "corrupt", "mode": "payload",
         "fraction": 1.0}, 1.0, allowed=STRING_FAULT | F.BOARD_ERROR, rehome=True, latches=False, settle_s=0.3,
         note="regression: ~1 in 60 flips hits the block timestamp; before the client checked timestamps against "
              "the host clock, they shifted board_ticks for good and 117-316 valid samples after re-homing were "
              "misdated by up to tens of ms (0.5 mm of walk)"),
    Case("replies duplicated 50 %", {"kind": "duplicate", "fraction": 0.5}, 1.0,
         note="duplicates must be discarded (stale tl), no sample affected"),
    Case("board silent for 1 s", {"kind": "silent"}, 1.0, F.BOARD_TIMEOUT, every_sample=True),
    Case(f"board silent 2.5 s (> outage_unhome_ms {OUTAGE_UNHOME_MS:.0f})", {"kind": "silent"}, 2.5,
         F.BOARD_TIMEOUT, every_sample=True, rehome=True, allowed=F.NOT_HOMED,
         note="the board may have been power-cycled: homing dropped"),
    Case("helmet pitched past the singular region (15 deg), board silent 80 ms there", {"kind": "silent"}, 0.08,
         F.BOARD_TIMEOUT, every_sample=True, pose_deg=(0.0, 15.0, 0.0),
         allowed=F.AMBIGUOUS | F.NEAR_SINGULAR | F.OUT_OF_WORKSPACE | F.FK_NOT_CONVERGED,
         note="past the singular configuration near +14 deg a_y the nominal-seeded solve lands on the "
              "other solution of the six lengths (1.9 mm off at 15 deg; the old core marked it VALID). After the "
              "silence the core must not give a valid pose until the pose is the only one (AMBIGUOUS meanwhile): "
              "recovery is timed from clear and includes the turn back. baseline_* include the turn there"),
    Case("encoder glitch spikes 400 counts, 1 % per string", {"kind": "glitch", "probability": 0.01,
         "jump_counts": 400}, 1.5, F.LENGTH_JUMP, "glitch_spikes", counter_share=0.9, rehome_if_latched=True,
         settle_s=0.3, note="one-sample spikes: released when the next reading comes back within the release window "
                            "(5 ms); a host stall over that window after a spike keeps the latch until re-homing"),
    Case("encoder slip 18 counts (0.3 mm) on string 2", {"kind": "glitch", "persistent": True, "legs": [1],
         "jump_counts": 18}, 1.0, allowed=F.LENGTH_JUMP, rehome=True, latches=False,
         note="near the jump detector's limit: if it is taken for motion, the poses must stay within the bound; "
              "if it is caught, it stays latched until re-homed"),
    Case("encoder slip 400 counts on string 2", {"kind": "glitch", "persistent": True, "legs": [1],
         "jump_counts": 400}, 0.5, F.LENGTH_JUMP, rehome=True, note="lost counts: latched until re-homed"),
    Case("board power-cycled, down 300 ms (< outage_unhome_ms)", {"down_ms": 300}, 0.5,
         F.NOT_HOMED, verb="power_cycle", rehome=True, latches=True, allowed=F.BOARD_TIMEOUT | F.LENGTH_JUMP,
         note="caught by the reset sentinel on the first reading after the outage (was a known bug: valid poses "
              "up to 5 mm off, because the counts alone cannot tell a reset near the power-up pose)"),
    Case("board power-cycled, back at once (down 0 ms)", {"down_ms": 0}, 0.3,
         F.NOT_HOMED, verb="power_cycle", rehome=True, latches=True, allowed=F.BOARD_TIMEOUT | F.LENGTH_JUMP,
         note="no outage at all: no read fails, only the reset sentinel can tell"),
    Case("string 3 detached", {"kind": "detach", "leg": 2}, 0.5, STRING_FAULT, rehome=True, settle_s=1.2,
         note="re-homed once the string is let out to the helmet again (100 mm/s): a string moving on its own is "
              "indistinguishable from helmet motion with six strings"),
]


@dataclass
class FaultRig:
    tmp: Path
    stack: contextlib.ExitStack
    results: list[dict] = field(default_factory=list)

    def start(self) -> None:
        self.udp = free_udp_port()
        self.ep = f"tcp/127.0.0.1:{free_tcp_port()}"
        cfg = self.tmp / "core.yaml"
        cfg.write_text(yaml.safe_dump({
            "rig": {"id": RIG}, "board": {"port": self.udp}, "zenoh": {"listen": [self.ep]},
            # as deployed (README, docs/reliability.md): the loop thread SCHED_FIFO where permitted (else a warning
            # and normal priority) -- a host stall of >~17 ms at a detach's onset hides it from the jump check
            "core": {"outage_unhome_ms": OUTAGE_UNHOME_MS, "realtime_priority": 20},
        }))  # fmt: skip
        self.core = self.stack.enter_context(spawn(stringpose_cmd(
            "core", "--config", str(cfg), "--calibration", str(PUBLISHED_CALIBRATION_FILE),
            "--calibration-id", "table2"), self.tmp, "core"))  # fmt: skip
        self.emulator = self.stack.enter_context(spawn(stringpose_cmd(
            "emulator", "--port", str(self.udp), "--rig", RIG, "--zenoh-connect", self.ep, "--motion", "walk",
            "--seed", "7"), self.tmp, "emulator"))  # fmt: skip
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

    def latched(self) -> bool:
        c = self.call(KEYS.cmd_counters)
        return bool(c["length_jump_latched"]) or not c["homed"]

    def ensure_valid(self) -> None:
        if self.latched():
            self.home()
        wait_until(lambda: self.sub.latest().valid, 10, "valid samples before the case", self.core)

    def board_counters(self) -> dict:
        return self.call(KEYS.cmd_counters)["board"]

    def turn(self, angles_deg: tuple[float, float, float], speed_deg_s: float) -> None:
        """The robot turns the helmet to ``angles_deg`` (a_z, a_y, a_x) at the nominal position; returns settled."""
        pose = [0.0, 0.0, 0.0, *(math.radians(a) for a in angles_deg)]
        r = self.emu("move", {"pose": pose, "speed_deg_s": speed_deg_s, "speed_mm_s": 50.0})
        time.sleep(r["duration_s"])
        wait_until(lambda: self.emu("state")["robot"]["settled"], 5, f"the robot settled at {angles_deg} deg")

    def walk_again(self) -> None:
        """Back to nominal and walking (a walk starts at zero offset: no jump)."""
        if any(abs(v) > 1e-9 for v in self.emu("state")["robot"]["target"]):
            self.turn((0.0, 0.0, 0.0), 15.0)
        self.emu("motion", {"kind": "walk"})


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("faults")
    with contextlib.ExitStack() as stack:
        r = FaultRig(tmp, stack)
        r.start()
        yield r


def _wait_recovered(rig: FaultRig, since_ns: int, timeout_s: float = 10.0) -> None:
    """Until the subscriber has seen ~0.2 s of valid samples after ``since_ns`` (or the timeout)."""
    deadline = time.monotonic() + timeout_s
    streak_start = None
    while time.monotonic() < deadline:
        s = rig.sub.latest()
        if s is not None and s.t_mono_ns > since_ns and s.valid:
            streak_start = streak_start or time.monotonic()
            if time.monotonic() - streak_start > 0.2:
                return
        else:
            streak_start = None
        time.sleep(0.01)


def run_case(rig: FaultRig, case: Case) -> dict:
    if case.pose_deg is not None:
        rig.emu("motion", {"kind": "hold"})  # drops the walk offset at once: may latch a jump (re-homed below)
        time.sleep(0.1)
    rig.ensure_valid()
    emu_before = rig.emu("state")
    board_before = rig.board_counters()
    stale_before = rig.sub.stats["stale_events"]
    rig.samples.take()
    rig.truth.take()
    rig.samples.active = rig.truth.active = True
    time.sleep(0.3)
    if case.pose_deg is not None:
        rig.turn(case.pose_deg, case.turn_deg_s)
    t_fault = now_ns()
    if case.fault is not None:
        rig.emu(case.verb, case.fault)
    t_ack = now_ns()  # the emulator applied the fault between t_fault and t_ack
    time.sleep(case.duration_s)
    t_clear = now_ns()
    if case.fault is not None and case.verb == "fault":
        rig.emu("fault", {"kind": "clear"})
    if case.pose_deg is not None:
        rig.turn((0.0, 0.0, 0.0), case.turn_deg_s)
    t_ref = t_clear
    rehomed = case.rehome
    if case.rehome_if_latched:
        time.sleep(case.settle_s)
        rehomed = rig.latched()
    if rehomed:
        # the fault latched: the samples stay invalid until the encoders are homed again
        if not case.rehome_if_latched:
            time.sleep(case.settle_s)
        t_ref = now_ns()
        rig.home()
    _wait_recovered(rig, t_ref)
    time.sleep(0.3)
    rig.samples.active = rig.truth.active = False
    samples = sorted(rig.samples.take(), key=lambda s: s.seq)
    truth = rig.truth.take()
    emu_after = rig.emu("state")
    board_after = rig.board_counters()

    check = check_against_truth(samples, truth)
    rec = recovered_at(samples, t_ref)
    t_rec = rec.t_mono_ns if rec is not None else None
    expect = int(case.expect)
    end = t_rec if t_rec is not None else (samples[-1].t_mono_ns + 1 if samples else t_ref)
    window = [s for s in samples if t_fault <= s.t_mono_ns < end]
    baseline = [s for s in samples if s.t_mono_ns < t_fault]
    affected = [s for s in window if not s.valid]
    with_expected = [s for s in window if s.flags & expect] if expect else []
    # invalidating flags neither the fault nor a loaded host's background read timeouts explain (AFTER_GAP: the
    # hold after any gap without readings, the fault's or the host's)
    explained = expect | case.allowed | F.BOARD_TIMEOUT | F.AFTER_GAP
    unexplained = [s for s in affected if _unexplained_bits(s.flags, explained)]
    background = [s for s in affected if not s.flags & (expect | case.allowed)]
    first = first_at_or_after(samples, t_ack, lambda s: bool(s.flags & expect)) if expect else None
    seqs = [s.seq for s in samples]
    gaps = sum(b - a - 1 for a, b in zip(seqs, seqs[1:], strict=False) if b > a + 1)
    flags_seen = 0
    for s in affected:
        flags_seen |= s.flags
    def fault_counts(state: dict) -> dict:  # the emulator's fault counters and its glitch counters
        return {**state["faults"]["counts"], **{k: v for k, v in state["board"]["stats"].items() if "glitch" in k}}

    counts_b, counts_a = fault_counts(emu_before), fault_counts(emu_after)
    injected = {k: counts_a[k] - counts_b.get(k, 0) for k in counts_a
                if isinstance(counts_a[k], int) and counts_a[k] != counts_b.get(k, 0)}
    client_keys = ("timeouts", "malformed", "dropped", "stale_tl", "duplicates", "late", "bad_timestamps")
    board_delta = {k: board_after.get(k, 0) - board_before.get(k, 0) for k in client_keys}
    result = {
        "fault": case.name,
        "params": case.fault,
        "duration_s": case.duration_s,
        "samples": len(samples),
        "baseline_invalid": sum(not s.valid for s in baseline),
        "baseline_samples": len(baseline),
        "affected": len(affected),
        "with_expected_flag": len(with_expected),
        "background_timeouts": len(background),
        "unexplained": len(unexplained),
        "injected": injected,
        "injected_n": injected.get(case.counter, 0) if case.counter else sum(injected.values()),
        "client_counters": {k: v for k, v in board_delta.items() if v},
        "detect_ms": ms(first.t_mono_ns, t_ack) if first is not None else None,
        "recover_ms": ms(t_rec, t_ref),
        "recovery": "after re-homing" if rehomed else "by itself",
        "flags_seen": flags_text(flags_seen),
        "seq_gaps": gaps,
        "stale_events": rig.sub.stats["stale_events"] - stale_before,
        "truth": check.summary(),
        "note": case.note,
        "known_bug": case.known_bug,
    }
    earlier = [r for r in rig.results if r["fault"] == case.name]
    for r in earlier:  # a rerun replaces the failed attempt (kept, for the report, under "earlier_attempts")
        rig.results.remove(r)
    result["earlier_attempts"] = [{k: r[k] for k in ("truth", "flags_seen", "recover_ms")} for r in earlier]
    rig.results.append(result)
    if check.violations:  # keep the evidence: every sample of the case, for analysis
        dump = rig.tmp / f"violations-{len(rig.results):02d}.jsonl"
        with dump.open("w") as f:
            f.write(json.dumps({"t_fault": t_fault, "t_clear": t_clear, "t_ref": t_ref}) + "\n")
            for smp in samples:
                f.write(json.dumps([smp.seq, smp.t_mono_ns, smp.board_ticks, smp.flags, smp.valid, smp.pos_mm,
                                    smp.lengths_mm]) + "\n")
        result["dump"] = str(dump)

    # ---- the checks
    assert rig.core.alive() and rig.core.pid == rig.core_pid, f"the core died or restarted:\n{rig.core.log()[-3000:]}"
    assert not inconsistent_validity(samples), inconsistent_validity(samples)[:5]
    assert check.n_matched > 0.8 * check.n_valid, f"too few samples matched the truth: {check.summary()}"
    assert not check.violations, (
        f"{case.name}: {len(check.violations)} VALID samples differ from the truth by more than {BOUND_MM} mm / "
        f"{BOUND_DEG} deg, e.g. (seq, mm, deg, flags) {check.violations[:5]}; timeline (ms from the fault): "
        f"{timeline(samples, t_fault, t_clear, t_ref)}"
    )
    if rec is None:
        c = rig.call(KEYS.cmd_counters, {"latches": False})
        raise AssertionError(
            f"{case.name}: no run of 50 valid samples after {'re-homing' if case.rehome else 'clear'}; core: homed "
            f"{c.get('homed')}, jump latched {c.get('length_jump_latched')}, homing lost: "
            f"{c.get('homing_lost_reason')!r}; timeline (ms from the fault): "
            f"{timeline(samples, t_fault, t_clear, t_ref)}"
        )
    if expect:
        assert first is not None, f"{case.name}: nothing flagged {flags_text(expect)}; seen {flags_text(flags_seen)}"
    if case.counter:
        n = injected.get(case.counter, 0)
        assert n > 0, f"{case.name}: the emulator injected nothing ({injected})"
        shown, lost = len(with_expected), 0.0
        if case.fault and case.fault.get("kind") == "glitch" and not case.fault.get("persistent"):
            # What the product does with a spike on a loaded host besides LENGTH_JUMP: one in a reply the
            # core took too late is never judged (BOARD_TIMEOUT: the emulator counted it all the same), one in the
            # first reading after a blind gap is held (AFTER_GAP: across the gap the jump check's acceleration
            # allowance may take it in; the hold's test does not). Held spikes are seen in the lengths; the spikes
            # lost in timed-out replies are what the spike rate makes of those reads.
            shown += len(_held_spikes(window))
            p_read = 1.0 - (1.0 - case.fault["probability"]) ** 6
            lost = p_read * sum(1 for s in window if s.flags & F.BOARD_TIMEOUT)
        result["counter_shown"], result["counter_lost_in_timeouts"] = shown, round(lost, 1)
        assert shown >= case.counter_share * (n - lost), (
            f"{case.name}: {n} faults injected (~{lost:.0f} in replies the core timed out) but only {shown} samples "
            f"flagged {flags_text(expect)}"
        )
    if case.every_sample:
        on = [s for s in samples if first is not None and first.t_mono_ns <= s.t_mono_ns < t_clear]
        flagged = [s for s in on if s.flags & expect and not s.valid]
        result["unflagged_under_fault"] = len(on) - len(flagged)
        assert on and len(flagged) >= case.every_share * len(on), [
            (s.seq, flags_text(s.flags)) for s in on if not s.flags & expect][:5]
        assert result["stale_events"] >= 1, "the subscriber's staleness watchdog did not fire"
    if case.rehome and case.latches:
        latched = [s for s in samples if t_clear + 100_000_000 <= s.t_mono_ns < t_ref]
        assert latched and not any(s.valid for s in latched), "valid samples before re-homing a latched fault"
    # a loaded host times reads out now and then (background); anything else must be explained by the fault
    assert len(background) <= max(10, 0.3 * len(window)), (case.name, "host too loaded?", len(background))
    assert len(unexplained) <= max(2, 0.005 * len(window)), (
        case.name, len(unexplained), [flags_text(s.flags) for s in unexplained[:10]])
    if case.fault and case.fault.get("kind") == "duplicate":  # every duplicate was recognized and discarded
        assert injected.get("duplicated", 0) > 0, injected
        assert board_delta["duplicates"] >= 0.95 * injected["duplicated"], (injected, board_delta)
    if case.fault and case.fault.get("kind") == "delay":
        assert board_delta["late"] + board_delta["stale_tl"] > 0, board_delta  # the late replies were discarded
    return result


def _held_spikes(window: list) -> list:
    """Samples held AFTER_GAP (not LENGTH_JUMP) whose lengths show a spike: a leg 5 mm or more off the median of the
    readings around it (the glitch case's spikes are 400 counts, 6.7 mm)."""
    read = [s for s in window if any(s.lengths_mm)]
    out = []
    for k, s in enumerate(read):
        if not s.flags & F.AFTER_GAP or s.flags & F.LENGTH_JUMP or s.valid:
            continue
        near = [r.lengths_mm for r in read[max(0, k - 3) : k] + read[k + 1 : k + 4]]
        if near and np.max(np.abs(np.asarray(s.lengths_mm) - np.median(np.asarray(near), axis=0))) >= 5.0:
            out.append(s)
    return out


@pytest.mark.parametrize("case", [pytest.param(c, marks=pytest.mark.xfail(strict=True, reason=c.known_bug))
                                  if c.known_bug else c for c in CASES], ids=[c.name for c in CASES])  # fmt: skip
def test_fault(rig, case):
    try:
        run_case(rig, case)
    finally:
        if case.pose_deg is not None:
            rig.walk_again()
        if case.known_bug:
            rig.home()  # whatever the bug left behind, the next case starts homed with the true offsets


def test_report(rig, tmp_path_factory):
    """Writes the per-fault report (JSON) and prints the table (run with -s to see it)."""
    assert rig.results, "no case ran"
    out = os.environ.get("STRINGPOSE_FAULT_REPORT")
    path = Path(out) if out else rig.tmp / "fault-report.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    calm = next((r for r in rig.results if r["params"] is None), None)
    report = {
        "bound": {"mm": BOUND_MM, "deg": BOUND_DEG},
        "calm_error": calm["truth"] if calm else None,
        "outage_unhome_ms": OUTAGE_UNHOME_MS,
        "cases": rig.results,
    }
    path.write_text(json.dumps(report, indent=1))
    print(f"\nfault report: {path}")
    print(format_table(rig.results))
    known = {c.name for c in CASES if c.known_bug}
    assert all(r["truth"]["violations"] == 0 for r in rig.results if r["fault"] not in known)


def timeline(samples, t_fault: int, t_clear: int, t_ref: int, limit: int = 60) -> str:
    """Runs of equal flags, with their start (ms after the fault) and length: what a failure message needs."""
    runs: list[list] = []
    for s in samples:
        if s.t_mono_ns < t_fault - 5_000_000:
            continue
        name = flags_text(s.flags) + ("" if s.valid else "!")
        if runs and runs[-1][0] == name:
            runs[-1][2] += 1
        else:
            runs.append([name, round((s.t_mono_ns - t_fault) / 1e6, 1), 1])
    marks = f"clear at {(t_clear - t_fault) / 1e6:.0f} ms, re-homed at {(t_ref - t_fault) / 1e6:.0f} ms"
    return marks + "; " + " ".join(f"{n}@{t}x{c}" for n, t, c in runs[:limit])


def format_table(results: list[dict]) -> str:
    head = f"{'fault':54s} {'samples':>7s} {'affected':>8s} {'injected':>9s} {'detect ms':>9s} {'recover ms':>10s} " \
           f"{'max err mm':>10s}  flags"
    lines = [head, "-" * len(head)]
    for r in results:
        inj = r["injected_n"]
        det = "-" if r["detect_ms"] is None else f"{r['detect_ms']:.1f}"
        rec = "-" if r["recover_ms"] is None else f"{r['recover_ms']:.1f}" + (" (R)" if r["recovery"] != "by itself"
                                                                            else "")
        mx = r["truth"]["max_mm"]
        lines.append(f"{r['fault'][:54]:54s} {r['samples']:7d} {r['affected']:8d} {inj:9d} {det:>9s} {rec:>10s} "
                     f"{'-' if mx is None else f'{mx:.3f}':>10s}  {r['flags_seen']}")
        for e in r.get("earlier_attempts", []):
            lines.append(f"{'  (failed attempt, rerun)':54s} violations {e['truth']['violations']}, max err "
                         f"{e['truth']['max_mm']} mm, flags {e['flags_seen']}")
    lines.append("(R): recovered after re-homing, as designed for faults that make the readings untrustworthy")
    return "\n".join(lines)
