"""The client package is light enough for a robot controller: it imports and works with none of the service's
heavy dependencies (numpy, scipy, fastapi, numba, ...) and nothing of the service itself."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

BLOCKED = ("numpy", "scipy", "fastapi", "numba", "starlette", "uvicorn", "pydantic", "matplotlib", "yaml",
           "prometheus_client", "stringpose")

PROBE = textwrap.dedent(
    """
    import importlib.abc, sys

    BLOCKED = set(sys.argv[1].split(","))

    class Block(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in BLOCKED:
                raise ImportError(f"blocked heavy import: {name}")
            return None

    sys.meta_path.insert(0, Block())
    for m in list(sys.modules):
        if m.split(".")[0] in BLOCKED:
            del sys.modules[m]

    import tempfile, time, os
    import stringpose_client
    from stringpose_client import messages, session, subscriber, rest, recorder
    from stringpose_client.messages import PoseSample, encode_pose, decode_pose, Flags, Keys

    s = PoseSample(seq=7, t_ns=1, t_mono_ns=2, board_ticks=3, pos_mm=[1.0, 2.0, 3.0], quat_wxyz=[1.0, 0, 0, 0],
                   euler_zyx_rad=[0.0, 0.0, 0.0], lengths_mm=[40.0] * 6, residual_mm=1e-9, iterations=2,
                   valid=True, flags=int(Flags.TARED), calibration="paper-table2")
    d = decode_pose(encode_pose(s))
    assert d == s, (d, s)
    assert Keys("rig1").pose == "stringpose/rig1/pose"

    path = os.path.join(tempfile.mkdtemp(), "x.sprec")
    rec = recorder.Recorder(path, subscribe=False)
    for i in range(50):
        rec.feed(encode_pose(s))
    assert rec.close()["written"] == 50
    r = recorder.Recording(path)
    cols = r.to_columns()
    assert len(cols["seq"]) == 50 and r.summary()["complete"]
    try:
        rest.ApiClient("http://127.0.0.1:9")
    except Exception as exc:
        raise AssertionError(exc)
    heavy = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)
    assert not heavy, heavy
    print("LIGHT-OK")
    """
)


def test_client_imports_and_decodes_without_heavy_dependencies():
    r = subprocess.run(
        [sys.executable, "-c", PROBE, ",".join(BLOCKED)],
        capture_output=True, text=True, timeout=60, cwd=REPO,
    )  # fmt: skip
    assert r.returncode == 0 and "LIGHT-OK" in r.stdout, r.stdout + r.stderr


def test_the_blocker_itself_blocks():
    """Guard against a probe that cannot fail: with the same finder, importing numpy must fail."""
    code = PROBE.split("import tempfile")[0] + "\nimport numpy\n"
    r = subprocess.run([sys.executable, "-c", code, ",".join(BLOCKED)], capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "blocked heavy import: numpy" in r.stderr


def test_flag_names_in_bit_order():
    from stringpose_client.messages import Flags, flag_names

    assert flag_names(int(Flags.AMBIGUOUS | Flags.LATE | Flags.NOT_HOMED)) == ["NOT_HOMED", "LATE", "AMBIGUOUS"]
    assert flag_names(0) == [] and flag_names(1 << 40) == []
