"""Run-time faults of the emulated board's replies: drop, delay, corrupt, duplicate, silent.

``ReplyFaults.apply(reply)`` turns one reply into what actually goes on the wire: a list of
``(delay_s, datagram)`` (empty: nothing is sent). Several faults can be active together; each has a
``fraction`` (probability per reply). The string-level faults (detach, glitch) act on the rig and counters
(see ``stringpose.emulator.app``), not here.

* drop {fraction=1.0, notify=False}: the reply is lost; with ``notify`` the board sends its 8-byte
  "packet dropped" trailer instead (what a real board does when it drops a request).
* delay {delay_ms, jitter_ms=0, fraction=1.0}: the reply leaves ``delay_ms`` (+ uniform jitter) late.
* corrupt {fraction=1.0, mode="header"}: ``header`` changes a field the host checks (tcode, transaction label,
  source node, block length field) so the reply fails the codec's checks; ``truncate`` cuts 1-8 bytes off the
  end (wrong length); ``payload`` flips one data bit — *not* detectable by the protocol (no reply CRCs), a
  reminder of what the client cannot catch.
* duplicate {fraction=1.0}: the reply is sent twice.
* silent {}: the board stops answering altogether (requests are still counted).
"""

from __future__ import annotations

import math
import random

KINDS = ("drop", "delay", "corrupt", "duplicate", "silent")
CORRUPT_MODES = ("header", "truncate", "payload")


def _fraction(params: dict, kind: str) -> float:
    f = params.get("fraction", 1.0)
    try:
        f = float(f)
    except (TypeError, ValueError):
        raise ValueError(f"fault {kind}: fraction must be a number in [0, 1], got {f!r}") from None
    if not 0.0 <= f <= 1.0:
        raise ValueError(f"fault {kind}: fraction must be in [0, 1], got {f}")
    return f


def _ms(params: dict, key: str, kind: str, default: float | None = None, hi: float = 5000.0) -> float:
    v = params.get(key, default)
    if v is None:
        raise ValueError(f"fault {kind}: {key} (ms) is required")
    try:
        v = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"fault {kind}: {key} must be a number of ms, got {v!r}") from None
    if not (math.isfinite(v) and 0.0 <= v <= hi):
        raise ValueError(f"fault {kind}: {key} must be in [0, {hi:g}] ms, got {v}")
    return v


class ReplyFaults:
    """The active reply faults and their counters."""

    def __init__(self, seed: int = 0) -> None:
        self.rng = random.Random(seed)
        self.active: dict[str, dict] = {}
        self.counts = {"dropped": 0, "drop_notices": 0, "delayed": 0, "corrupted": 0, "duplicated": 0,
                       "silenced": 0}
        self._drop = self._delay = self._corrupt = self._dup = 0.0
        self._silent = False

    def set(self, kind: str, params: dict) -> dict:
        """Switch a fault on (or change it). Returns the normalized parameters."""
        if kind == "drop":
            p = {"fraction": _fraction(params, kind), "notify": bool(params.get("notify", False))}
        elif kind == "delay":
            p = {"delay_ms": _ms(params, "delay_ms", kind), "jitter_ms": _ms(params, "jitter_ms", kind, 0.0),
                 "fraction": _fraction(params, kind)}
        elif kind == "corrupt":
            mode = params.get("mode", "header")
            if mode not in CORRUPT_MODES:
                raise ValueError(f"fault corrupt: mode must be one of {list(CORRUPT_MODES)}, got {mode!r}")
            p = {"fraction": _fraction(params, kind), "mode": mode}
        elif kind == "duplicate":
            p = {"fraction": _fraction(params, kind)}
        elif kind == "silent":
            p = {}
        else:
            raise ValueError(f"fault kind {kind!r} is not a reply fault; reply faults: {list(KINDS)}")
        self.active[kind] = p
        self._refresh()
        return p

    def clear(self, kind: str | None = None) -> None:
        if kind is None:
            self.active.clear()
        else:
            self.active.pop(kind, None)
        self._refresh()

    def _refresh(self) -> None:
        a = self.active
        self._drop = a["drop"]["fraction"] if "drop" in a else 0.0
        self._delay = a["delay"]["fraction"] if "delay" in a else 0.0
        self._corrupt = a["corrupt"]["fraction"] if "corrupt" in a else 0.0
        self._dup = a["duplicate"]["fraction"] if "duplicate" in a else 0.0
        self._silent = "silent" in a
        self.any = bool(a)

    any = False

    @property
    def silent(self) -> bool:
        return self._silent

    def apply(self, reply: bytes, trailer_offset: int | None = None) -> list[tuple[float, bytes]]:
        """One reply -> the datagrams to send, each with its delay (s)."""
        if self._silent:
            self.counts["silenced"] += 1
            return []
        rnd = self.rng.random
        if self._drop and rnd() < self._drop:
            self.counts["dropped"] += 1
            if self.active["drop"]["notify"]:
                self.counts["drop_notices"] += 1
                trailer = bytearray(reply[-8:])
                trailer[0] |= 0x02  # packet dropped
                return [(0.0, bytes(trailer))]
            return []
        if self._corrupt and rnd() < self._corrupt:
            self.counts["corrupted"] += 1
            reply = self.corrupted(reply, self.active["corrupt"]["mode"])
        delay = 0.0
        if self._delay and rnd() < self._delay:
            d = self.active["delay"]
            delay = (d["delay_ms"] + d["jitter_ms"] * rnd()) * 1e-3
            self.counts["delayed"] += 1
        out = [(delay, reply)]
        if self._dup and rnd() < self._dup:
            self.counts["duplicated"] += 1
            out.append((delay, reply))
        return out

    def corrupted(self, reply: bytes, mode: str) -> bytes:
        b = bytearray(reply)
        rnd = self.rng
        if mode == "truncate":
            return bytes(b[: max(0, len(b) - rnd.randint(1, 8))])
        if mode == "payload":
            # a data byte only (quadlet response: bytes 12-15; block: 20 .. 20+N-1), never a CRC or the trailer
            lo, hi = (20, len(b) - 12) if len(b) > 32 else (12, 16)
            b[rnd.randrange(lo, hi)] ^= 1 << rnd.randrange(8)
            return bytes(b)
        # header: break one field the host checks
        tcode = (b[3] >> 4) & 0xF
        choices = ["tcode", "tl", "node"] + (["length"] if tcode == 7 else [])
        what = rnd.choice(choices)
        if what == "tcode":
            b[3] = (b[3] & 0x0F) | (((tcode ^ rnd.choice((1, 2, 3, 8))) & 0xF) << 4)
        elif what == "tl":
            b[2] ^= (rnd.randrange(1, 64) << 2) & 0xFC
        elif what == "node":
            b[5] ^= rnd.randrange(1, 64) & 0x3F
        else:
            b[12 + rnd.randrange(2)] ^= 0x04 << rnd.randrange(0, 6)  # block length field (bytes 12-13)
        return bytes(b)

    def describe(self) -> dict:
        return {"active": {k: dict(v) for k, v in self.active.items()}, "counts": dict(self.counts)}
