"""The typed core-command payloads of the wire contract: the bytes the API sends are the maps it sent before
the types, a decoder ignores fields it does not know, and the core's parser reads them (refusing unknown fields)."""

from __future__ import annotations

import msgpack
import pytest

from stringpose.core.commands import CommandError, decode_command, parse_counters, parse_homing, parse_tare
from stringpose_client.messages import (
    WIRE_VERSION,
    ActivateCalibrationCommand,
    CountersCommand,
    HomingCommand,
    TareCommand,
    encode_map,
)

GEOMETRY = {"name": "cal-1", "legs": [{"B_mm": [1.0, 2.0, 3.0], "H_mm": [4.0, 5.0, 6.0], "dL_mm": 0.5}] * 6}


@pytest.mark.parametrize(
    ("cmd", "as_map"),
    [
        (HomingCommand("enter"), {"action": "enter"}),
        (HomingCommand("leave"), {"action": "leave"}),
        (
            HomingCommand("set_offsets", (1, -2, 3, 4, 5, 6)),
            {"action": "set_offsets", "offsets_counts": [1, -2, 3, 4, 5, 6]},
        ),
        (
            HomingCommand("set_offsets", [1, 2, 3, 4, 5, 6], 4242),
            {"action": "set_offsets", "offsets_counts": [1, 2, 3, 4, 5, 6], "reset_sentinel": 4242},
        ),
        (ActivateCalibrationCommand(id="designed"), {"id": "designed"}),
        (ActivateCalibrationCommand(id="cal-1", geometry=GEOMETRY), {"id": "cal-1", "geometry": GEOMETRY}),
        (TareCommand("set"), {"action": "set"}),
        (CountersCommand(latches=True), {"latches": True}),
    ],
)
def test_typed_commands_put_the_same_bytes_on_the_wire(cmd, as_map):
    assert cmd.to_map() == as_map
    assert cmd.encode() == encode_map(as_map)
    assert type(cmd).decode(cmd.encode()).to_map() == as_map


def test_a_decoder_ignores_fields_it_does_not_know():
    payload = msgpack.packb({"v": WIRE_VERSION, "action": "enter", "added_in_v1_5": 7})
    assert HomingCommand.decode(payload) == HomingCommand("enter")


def test_the_core_parses_the_typed_payloads_and_still_refuses_unknown_fields():
    m = decode_command(HomingCommand("set_offsets", [1, 2, 3, 4, 5, 6], 9).encode(), "homing")
    req = parse_homing(m)
    assert (req.action, req.offsets_counts, req.reset_sentinel) == ("set_offsets", (1, 2, 3, 4, 5, 6), 9)
    assert parse_tare(decode_command(TareCommand("clear").encode(), "tare")) == "clear"
    assert parse_counters(decode_command(CountersCommand().encode(), "counters")) is True
    assert parse_counters(decode_command(CountersCommand(latches=False).encode(), "counters")) is False
    with pytest.raises(CommandError, match="unknown field"):
        parse_homing({"action": "enter", "extra": 1})
    with pytest.raises(CommandError, match="latches must be true or false"):
        parse_counters({"latches": None})
