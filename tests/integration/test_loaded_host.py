"""The pose stream on a loaded host (issue 25): two CPU hogs beside the emulated rig, the core as shipped.

Measured before issue 25 (20 s, two hogs, 2-core machine): 0.754 received / 0.360 valid with nothing real-time; the
hold after a blind gap restarted at every 2-4 ms gap. Now the core takes SCHED_FIFO where the host permits, and
without it the hold carries its reel-in test across the sparse readings. Two runs (10 s beside two hogs each; the
hogs end by themselves and are killed at the end however the test ends):

* as shipped (real-time where permitted): no VALID sample further than 0.5 mm / 0.2 deg from the truth, ``valid``
  agrees with the flags; and, where the core's status says it runs real-time, received >= 0.98 and valid >= 0.98.
  Where it does not (a CI runner that refuses it), the fractions are reported, not asserted;
* the core refused real-time (CAP_SYS_NICE dropped, ``ulimit -r 0``; configured off where that cannot be done): its
  status says ``realtime`` false with the reason, its log has the one refusal line, and still no VALID sample is
  further than 0.5 mm from the truth. The fractions are reported.

The figures go to ``<tmp>/loaded-host.json`` and are printed (``pytest -s``); bench/loaded_host.py measures the
issue's table (quiet and loaded, with and without permission) on a quieter host.
"""

from __future__ import annotations

import json

import pytest

from tests.support.loadrig import LoadedRig, refused_prefix

pytestmark = pytest.mark.integration

SECONDS = 10.0
HOGS = 2


def _report(tmp_path, name: str, m) -> dict:
    d = {"run": name, **m.as_dict()}
    path = tmp_path / "loaded-host.json"
    with path.open("a") as f:
        f.write(json.dumps(d) + "\n")
    print(f"\n{name}: received {m.received_fraction:.3f} valid {m.valid_fraction:.3f} over {m.ticks} ticks, "
          f"realtime {m.realtime}, load {m.load_1min:.1f}, truth {m.truth}")  # fmt: skip
    return d


def _safety(m) -> None:
    assert m.ticks > 0.5 * SECONDS * 1000 * 0.3, f"too few ticks seen: {m.ticks}"
    assert not m.inconsistent, m.inconsistent[:5]
    assert not m.violations, f"VALID samples off the truth (seq, mm, deg, flags): {m.violations[:5]}"
    assert m.truth["matched"] >= 0.8 * m.truth["valid"], m.truth


def test_as_shipped_beside_two_cpu_hogs(tmp_path):
    with LoadedRig(tmp_path, "default") as rig:
        m = rig.measure(SECONDS, hogs=HOGS)
    _report(tmp_path, "as shipped, two hogs", m)
    _safety(m)
    if m.realtime:
        assert m.received_fraction >= 0.98 and m.valid_fraction >= 0.98, m.as_dict()
    else:
        print(f"the core is not real-time on this host ({m.realtime_reason}): availability reported, not asserted")


def test_refused_real_time_beside_two_cpu_hogs(tmp_path):
    mode = "refused" if refused_prefix() is not None else "off"
    with LoadedRig(tmp_path, mode) as rig:
        m = rig.measure(SECONDS, hogs=HOGS)
        log = rig.core.log()
    _report(tmp_path, f"real-time {mode}, two hogs", m)
    assert m.realtime is False and m.realtime_reason, m.as_dict()
    if mode == "refused":
        assert "real-time refused" in log and "cap_add" in log and "ulimit -r" in log, log[-2000:]
    _safety(m)
