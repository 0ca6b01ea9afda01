"""The REST models that mirror another definition are derived from it: the loop's fields from the core's status
message (messages.Status), a calibration record's from the store's (calibration/store.py). A field added there shows
in the API without a second edit, and the OpenAPI snapshot (tests/unit/test_api_http.py) pins what they say."""

from __future__ import annotations

from typing import get_type_hints

from stringpose.api.console.frames import LOOP_FIELDS
from stringpose.api.models import CalibrationRecordOut, CalibrationSummary, LoopStats
from stringpose.calibration.store import RECORD_FIELDS, CalibrationStore
from stringpose.config import published_calibration
from stringpose_client.messages import Status


def test_loop_stats_are_the_status_message_fields_typed_as_the_wire_types_them():
    hints = get_type_hints(Status)
    assert tuple(LoopStats.model_fields) == LOOP_FIELDS
    assert {n: f.annotation for n, f in LoopStats.model_fields.items()} == {n: hints[n] for n in LOOP_FIELDS}


def test_a_stored_record_round_trips_through_the_record_models(tmp_path):
    store = CalibrationStore.open(tmp_path, "rig1")
    rec = store.add(published_calibration(), {"kind": "test"}, dataset_hash="0" * 64, source="import", note="n")
    full = CalibrationRecordOut.model_validate(rec.to_dict()).model_dump(by_alias=True)
    assert full == rec.to_dict()
    assert set(CalibrationRecordOut.model_fields) - {"schema_"} | {"schema"} == set(RECORD_FIELDS) | {"record_sha256"}
    summary = CalibrationSummary.model_validate(rec.summary()).model_dump(by_alias=True)
    assert summary == rec.summary() and "report" not in summary
