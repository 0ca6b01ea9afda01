"""``stringpose router``: the configuration it runs (router mode, multicast scouting off, endpoints) and its errors."""

from __future__ import annotations

import json

import pytest

from stringpose import cli
from stringpose.tools.router import DEFAULT_LISTEN, router_config
from tests.support.processes import REPO

ZENOHD = REPO / "docker" / "zenohd.json5"


def _get(conf, key):
    return json.loads(conf.get_json(key))


def test_the_compose_file_runs_as_a_router_without_multicast():
    conf = router_config(ZENOHD, None, None)
    assert _get(conf, "mode") == "router"
    assert _get(conf, "scouting/multicast/enabled") is False
    assert _get(conf, "listen/endpoints") == ["tcp/0.0.0.0:7447"]  # the file's own endpoint


def test_multicast_and_peer_mode_in_a_file_are_overridden(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text(
        '{ mode: "peer", scouting: { multicast: { enabled: true } }, listen: { endpoints: ["tcp/0.0.0.0:1"] } }'
    )
    conf = router_config(f, ["tcp/127.0.0.1:7999"], ["tcp/127.0.0.1:7998"])
    assert _get(conf, "mode") == "router"
    assert _get(conf, "scouting/multicast/enabled") is False
    assert _get(conf, "listen/endpoints") == ["tcp/127.0.0.1:7999"]
    assert _get(conf, "connect/endpoints") == ["tcp/127.0.0.1:7998"]


def test_without_a_file_it_listens_on_loopback():
    assert _get(router_config(None, None, None), "listen/endpoints") == [DEFAULT_LISTEN]
    assert DEFAULT_LISTEN.startswith("tcp/127.0.0.1:")


@pytest.mark.parametrize("content", [None, "{ this is not json5"])
def test_a_missing_or_broken_file_is_a_clear_error(tmp_path, capsys, content):
    f = tmp_path / "z.json5"
    if content is not None:
        f.write_text(content)
    assert cli.main(["router", "-c", str(f)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("stringpose router: ") and str(f) in err
