"""The core's own record of a window of ticks: every sample it published, read back from its pose history.

A subscriber on a loaded host is scheduled no better than the core it watches: beside two CPU hogs it may receive a
fraction of the samples, and fractions counted from what it received say more about the observer than about the
core. The core keeps each sample it published in its pose history (``stringpose/<rig>/pose/history``,
``core.pose_history_samples`` of them) and says which seqs it never published (ticks it skipped), so a window given
by its first and last seq can be read back complete once the load is gone: ``fetch_history`` asks for it in ranges
and returns the samples in seq order, the skipped seqs and the seqs no reply covered (asked again, then reported:
never silently dropped).

``InvalidReasons`` counts the invalid samples of a window by their flags, each combination and each flag alone.
"""

from __future__ import annotations

import contextlib
from collections import Counter
from dataclasses import dataclass, field

import msgpack
import zenoh

from stringpose_client.messages import INVALIDATING_FLAGS, PoseSample, decode_pose, encode_map, flag_names

QUERY_SEQS = 5_000  # seqs per history query (the core answers in chunks of 100)


@dataclass
class CoreRecord:
    """Seqs ``first..last`` as the core recorded them."""

    first: int
    last: int
    samples: list[PoseSample] = field(default_factory=list)  # published, in seq order
    skipped: set[int] = field(default_factory=set)  # ticks the core never published
    missing: list[int] = field(default_factory=list)  # neither: not kept any more, or no reply came (must be empty)

    @property
    def ticks(self) -> int:
        return self.last - self.first + 1 if self.last >= self.first else 0


def _ask(session, key: str, a: int, b: int, timeout_s: float) -> tuple[dict[int, PoseSample], set[int]]:
    got: dict[int, PoseSample] = {}
    skipped: set[int] = set()
    replies = session.get(key, payload=encode_map({"from": a, "to": b}),
                          consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout_s)  # fmt: skip
    for r in replies:
        if r.ok is None:
            continue
        with contextlib.suppress(Exception):
            m = msgpack.unpackb(r.ok.payload.to_bytes(), raw=False)
            for p in m["samples"]:
                s = decode_pose(p)
                if a <= s.seq <= b:
                    got[s.seq] = s
            skipped.update(int(q) for q in m["skipped"] if a <= int(q) <= b)
    return got, skipped


def fetch_history(session, key: str, first: int, last: int, timeout_s: float = 10.0, attempts: int = 3) -> CoreRecord:
    """Seqs ``first..last`` from the core's pose history at ``key`` (see the module docstring)."""
    got: dict[int, PoseSample] = {}
    skipped: set[int] = set()
    todo = [(a, min(a + QUERY_SEQS - 1, last)) for a in range(first, last + 1, QUERY_SEQS)]
    for _ in range(attempts):
        for a, b in todo:
            g, sk = _ask(session, key, a, b, timeout_s)
            got.update(g)
            skipped |= sk
        holes = [q for q in range(first, last + 1) if q not in got and q not in skipped]
        if not holes:
            break
        todo = [(q, q) for q in holes] if len(holes) < 50 else [(holes[0], holes[-1])]
    missing = [q for q in range(first, last + 1) if q not in got and q not in skipped]
    return CoreRecord(first, last, [got[q] for q in sorted(got)], skipped, missing)


class InvalidReasons:
    """The invalid samples by their invalidating flags: ``combos`` ("AFTER_GAP|LATE": n) and ``flags`` (per flag)."""

    def __init__(self, samples: list[PoseSample]) -> None:
        inv = [s for s in samples if not s.valid]
        self.count = len(inv)
        self.combos = Counter("|".join(flag_names(s.flags & int(INVALIDATING_FLAGS))) or "-" for s in inv)
        self.flags = Counter(n for s in inv for n in flag_names(s.flags & int(INVALIDATING_FLAGS)))

    def as_dict(self, top: int = 8) -> dict:
        return {"invalid": self.count, "by_flag": dict(self.flags.most_common()),
                "by_combination": dict(self.combos.most_common(top))}  # fmt: skip


@dataclass
class Window:
    """A window of ticks as the core recorded them, the emulator's truth as the observer received it, and what the
    observer received live (for comparison only: nothing is judged from it)."""

    seconds: float
    hogs: int
    record: CoreRecord
    truth: object  # faultkit.TruthIndex
    live_received: int  # samples of the window this process's subscriber received as they were published
    load_1min: float
    observer_cpu_s: float  # this process's CPU time in the window (its share of the host, taken from the others)
    realtime: bool | None  # the core's status
    core_cpu_s: float = 0.0  # the core process's CPU time in the window

    def summary(self) -> dict:
        """Fractions of the window's ticks (published, valid, received live), the VALID samples off the truth
        (must be 0), valid disagreeing with the flags (must be 0), the invalid ones' reasons, and the truth."""
        from tests.support.faultkit import check_against_truth, inconsistent_validity

        rec = self.record
        n = max(rec.ticks, 1)
        chk = check_against_truth(rec.samples, self.truth)
        t = getattr(self.truth, "t", [])
        truth_span = (int(t[-1]) - int(t[0])) / 1e6 + 1 if len(t) > 1 else 0.0
        return {
            "seconds": self.seconds, "hogs": self.hogs, "ticks": rec.ticks, "published": len(rec.samples) / n,
            "skipped": len(rec.skipped) / n, "missing": len(rec.missing),
            "valid": sum(s.valid for s in rec.samples) / n, "received_live": self.live_received / n,
            "valid_of_published": sum(s.valid for s in rec.samples) / max(len(rec.samples), 1),
            "violations": len(chk.violations), "violations_first": chk.violations[:5],
            "inconsistent": len(inconsistent_validity(rec.samples)), "reasons": InvalidReasons(rec.samples).as_dict(),
            "truth": chk.summary(), "truth_received": len(t) / truth_span if truth_span else 0.0,
            "load_1min": self.load_1min, "observer_cpu_share": self.observer_cpu_s / self.seconds,
            "core_cpu_share": self.core_cpu_s / self.seconds,
            "core_cpu_us_per_sample": 1e6 * self.core_cpu_s / max(len(rec.samples), 1),
            "core_realtime": self.realtime,
        }  # fmt: skip
