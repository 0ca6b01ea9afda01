"""A core command that timed out is sent again when idempotent, at most COMMAND_RETRIES times, and the running job
says so in its messages (api/link.py ``core_command``; api/jobs.py ``Job.note``). Refusals are never retried."""

from __future__ import annotations

import pytest

from stringpose.api import link as link_mod
from stringpose.api.errors import CoreRefused, CoreUnavailable
from stringpose.api.jobs import SUCCEEDED, JobManager
from stringpose.api.link import CoreLink, idempotent
from stringpose_client.messages import encode_map

OK = (True, encode_map({"ok": True, "counts": [0] * 6}))
ZENOH_TIMEOUT = (False, b"Timeout")
REFUSED = (True, encode_map({"ok": False, "error": "homing: offsets put a reading outside the window"}))


@pytest.fixture(autouse=True)
def _no_pause(monkeypatch):
    monkeypatch.setattr(link_mod, "COMMAND_RETRY_PAUSE_S", 0.0)


def scripted(replies):
    """A CoreLink whose queries get ``replies`` in turn ([]: nobody answered in time)."""
    link = CoreLink("rig1", ["tcp/127.0.0.1:1"])
    sent = []

    def get(key, payload, timeout_s):
        sent.append(key)
        return replies[len(sent) - 1]

    link._get_blocking = get  # the seam: the Zenoh get
    return link, sent


@pytest.mark.parametrize("first", [[], [ZENOH_TIMEOUT]], ids=["no-answer", "zenoh-timeout"])
async def test_a_timed_out_idempotent_command_is_sent_again_and_the_job_says_so(first):
    link, sent = scripted([first, [OK]])
    jobs = JobManager()

    async def fn(job):
        return await link.core_command("counters", {"latches": True})

    job = jobs.submit("homing", "rig1", fn)
    await jobs.wait(job.id, 5)
    assert job.state == SUCCEEDED and len(sent) == 2 and link.command_retries == 1
    notes = job.to_dict()["progress"]["detail"]["notes"]
    assert len(notes) == 1 and "counters timed out" in notes[0] and "attempt 2 of 3" in notes[0]


async def test_the_retries_are_bounded_and_the_error_says_how_many_attempts():
    link, sent = scripted([[]] * 10)
    with pytest.raises(CoreUnavailable, match="after 3 attempts"):
        await link.core_command("homing", {"action": "set_offsets", "offsets_counts": [1] * 6})
    assert len(sent) == 1 + link_mod.COMMAND_RETRIES


async def test_a_refusal_is_not_retried():
    link, sent = scripted([[REFUSED], [OK]])
    with pytest.raises(CoreRefused, match="outside the window"):
        await link.core_command("homing", {"action": "set_offsets", "offsets_counts": [1] * 6})
    assert len(sent) == 1 and link.command_retries == 0


async def test_a_command_whose_effect_depends_on_when_it_lands_is_not_retried():
    link, sent = scripted([[], [OK]])
    with pytest.raises(CoreUnavailable):
        await link.core_command("tare", {"action": "set"})
    assert len(sent) == 1


def test_which_commands_are_idempotent():
    assert idempotent("counters", {}) and idempotent("activate_calibration", {"id": "x"})
    assert all(idempotent("homing", {"action": a}) for a in ("enter", "leave", "clear", "set_offsets"))
    assert not idempotent("tare", {"action": "set"}) and idempotent("tare", {"action": "clear"})
    assert not idempotent("anything-else", {})
