"""The emulated rig recording on loopback, for the reconstruction hand-off's integration tests.

``recording_rig(tmp_path, cfg, seconds)`` starts ``stringpose emulator`` (walking subject, seed 4; or
``emulator_args``) and ``stringpose core`` (the published calibration, homed with the emulator's true offsets) from
the config file ``cfg``, waits for a valid pose, runs ``stringpose record`` for ``seconds`` and yields
``(emulator_endpoint, recording_path)`` while both processes still run (the caller may ask the emulator what it
saw); they are stopped on exit. ``name``: the recording's and the logs' name (default ``run``). ``more``: after
the first recording, for each ``(name, seconds, motion)`` the emulator's motion command ``motion`` is sent and
``name.sprec`` recorded for ``seconds`` (one rig for several motions).
"""

from __future__ import annotations

import contextlib
import subprocess
from collections.abc import Iterator
from pathlib import Path

import msgpack

from stringpose.loopback import emulated_rig
from stringpose_client.messages import encode_map
from stringpose_client.session import open_session
from tests.integration.test_clients_rig import CALIBRATION, RIG
from tests.support.processes import REPO, stringpose_cmd


def run_cli(args, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(args, capture_output=True, text=True, timeout=timeout, cwd=REPO)


@contextlib.contextmanager
def recording_rig(
    tmp_path: Path,
    cfg: Path,
    seconds: float,
    emulator_args: tuple[str, ...] = ("--motion", "walk", "--seed", "4"),
    name: str = "run",
    more: tuple[tuple[str, float, dict], ...] = (),
) -> Iterator[tuple[str, Path]]:
    rec = tmp_path / f"{name}.sprec"
    logs = "" if name == "run" else f"{name}-"
    with emulated_rig(tmp_path, RIG, calibration=CALIBRATION, config=cfg, emulator_args=emulator_args,
                      log_prefix=logs, cwd=REPO) as rig:  # fmt: skip
        ep = rig.core_endpoint
        r = run_cli(
            stringpose_cmd("record", str(rec), "--zenoh-connect", ep, "--duration", str(seconds), "--quiet"),
            timeout=seconds + 60,
        )
        assert r.returncode == 0, r.stdout + r.stderr
        for more_name, more_s, motion in more:  # the same rig, another motion, another recording
            emulator_command(rig.emulator_endpoint, "motion", motion)
            r = run_cli(
                stringpose_cmd("record", str(tmp_path / f"{more_name}.sprec"), "--zenoh-connect", ep, "--duration",
                               str(more_s), "--quiet"),
                timeout=more_s + 60,
            )  # fmt: skip
            assert r.returncode == 0, r.stdout + r.stderr
        yield rig.emulator_endpoint, rec


def emulator_command(endpoint: str, name: str, payload: dict) -> dict:
    """One of the emulator's Zenoh commands (emulator/app.py ``COMMAND_HELP``); its reply."""
    s = open_session("client", [endpoint], [])
    try:
        for _ in range(50):
            for r in s.get(f"stringpose/{RIG}/emulator/cmd/{name}", payload=encode_map(payload), timeout=2.0):
                if r.ok is not None:
                    return msgpack.unpackb(r.ok.payload.to_bytes())
    finally:
        s.close()
    raise AssertionError(f"the emulator did not answer its {name} command")
