"""The versioned calibration store: atomic, never overwritten, crash-safe, checksummed."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from stringpose.calibration.store import (
    DESIGNED_ID,
    PAPER_TABLE2_ID,
    CalibrationExists,
    CalibrationStore,
    CorruptRecord,
    UnknownCalibration,
    dataset_sha256,
    load_active_geometry,
    seed_paper_calibrations,
)
from stringpose.config import designed_geometry, published_calibration

REPO = Path(__file__).resolve().parents[2]


def _add(store: CalibrationStore, dl: float = 1.0, **kw):
    g = designed_geometry()
    g2 = type(g)(g.base_mm, g.helmet_mm, g.dl_mm + dl, name="x")
    ds = {"raw_lengths_mm": [[dl] * 6], "poses": [[0.0] * 6]}
    return store.add(g2, {"rms_mm": 0.01}, dataset_hash=dataset_sha256(ds), source="dataset", dataset=ds, **kw)


def _snapshot(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_add_get_list_roundtrip(tmp_path):
    store = CalibrationStore.open(tmp_path, "rig1")
    rec = _add(store)
    got = store.get(rec.id)
    assert got == rec
    assert np.allclose(got.to_geometry().dl_mm, designed_geometry().dl_mm + 1.0)
    assert got.rig_id == "rig1" and len(got.dataset_sha256) == 64 and got.created_at.endswith("Z")
    records, problems = store.list()
    assert [r.id for r in records] == [rec.id] and problems == []
    assert store.get_dataset(rec.dataset_sha256)["raw_lengths_mm"] == [[1.0] * 6]


def test_records_are_never_overwritten(tmp_path):
    store = CalibrationStore.open(tmp_path, "rig1")
    rec = _add(store, cal_id="fixed")
    before = (store.records_dir / "fixed.json").read_bytes()
    with pytest.raises(CalibrationExists):
        _add(store, dl=2.0, cal_id="fixed")
    assert (store.records_dir / "fixed.json").read_bytes() == before
    assert store.get("fixed") == rec


def test_generated_ids_are_unique(tmp_path):
    store = CalibrationStore.open(tmp_path, "rig1")
    ids = {_add(store, created_ns=1_700_000_000_000_000_000).id for _ in range(3)}
    assert len(ids) == 3


def test_active_pointer_and_rollback(tmp_path):
    store = CalibrationStore.open(tmp_path, "rig1")
    a, b = _add(store, dl=1.0), _add(store, dl=2.0)
    assert store.active_id() is None
    store.set_active(a.id)
    store.set_active(b.id)
    p = store.set_active(a.id)  # roll back
    assert p["id"] == a.id and p["previous"] == b.id
    assert [h["id"] for h in p["history"]] == [a.id, b.id, a.id]
    cal_id, geo = load_active_geometry(tmp_path, "rig1")
    assert cal_id == a.id and np.allclose(geo.dl_mm, 1.0)


def test_activate_unknown_id_changes_nothing(tmp_path):
    store = CalibrationStore.open(tmp_path, "rig1")
    a = _add(store)
    store.set_active(a.id)
    snap = _snapshot(tmp_path)
    with pytest.raises(UnknownCalibration):
        store.set_active("nope")
    with pytest.raises(UnknownCalibration):
        store.set_active("../../etc/passwd")
    assert _snapshot(tmp_path) == snap


def test_nan_in_report_is_refused_before_writing(tmp_path):
    store = CalibrationStore.open(tmp_path, "rig1")
    snap = _snapshot(tmp_path)
    with pytest.raises(ValueError):
        store.add(designed_geometry(), {"rms": float("nan")}, dataset_hash="0" * 64, source="dataset")
    assert _snapshot(tmp_path) == snap


def test_damaged_record_is_detected(tmp_path):
    store = CalibrationStore.open(tmp_path, "rig1")
    rec = _add(store)
    path = store.records_dir / f"{rec.id}.json"
    d = json.loads(path.read_text())
    d["geometry"]["legs"][0]["dL_mm"] = 99.0
    os.chmod(path, 0o644)
    path.write_text(json.dumps(d))
    with pytest.raises(CorruptRecord, match="checksum"):
        store.get(rec.id)
    records, problems = store.list()
    assert records == [] and len(problems) == 1


@pytest.mark.parametrize("step", ["tmp_written", "linked"])
def test_failure_hook_mid_write_leaves_store_intact(tmp_path, step):
    store = CalibrationStore.open(tmp_path, "rig1")
    a = _add(store)
    store.set_active(a.id)
    snap = _snapshot(tmp_path)

    def boom(s: str, path: Path) -> None:
        if s == step and path.parent.name == "calibrations":
            raise RuntimeError(f"simulated crash at {s}")

    store.hook = boom
    with pytest.raises(RuntimeError, match="simulated crash"):
        _add(store, dl=5.0, cal_id="new-one")
    store.hook = lambda s, p: None
    after = _snapshot(tmp_path)
    if step == "tmp_written":
        # nothing of the new record is visible; the dataset of the new record may be (content addressed)
        assert not (store.records_dir / "new-one.json").exists()
        assert {k: v for k, v in after.items() if "datasets" not in k} == {
            k: v for k, v in snap.items() if "datasets" not in k
        }
    else:
        # linked: the record is complete and valid (the crash came after the atomic step)
        assert store.get("new-one").id == "new-one"
    assert store.get(a.id) == a and store.active_id() == a.id
    assert not list(tmp_path.rglob(".tmp-*"))


def test_active_pointer_failure_keeps_old_pointer(tmp_path):
    store = CalibrationStore.open(tmp_path, "rig1")
    a, b = _add(store, dl=1.0), _add(store, dl=2.0)
    store.set_active(a.id)

    def boom(s: str, path: Path) -> None:
        if s == "tmp_written":
            raise RuntimeError("simulated crash before rename")

    store.hook = boom
    with pytest.raises(RuntimeError):
        store.set_active(b.id)
    assert store.active_id() == a.id


CRASH_SCRIPT = textwrap.dedent(
    """
    import os, sys
    from stringpose.calibration.store import CalibrationStore
    from stringpose.config import published_calibration
    def hook(step, path):
        if step == sys.argv[2] and path.name != "datasets":
            os._exit(17)  # the process dies here: no cleanup, no finally blocks
    store = CalibrationStore.open(sys.argv[1], "rig1", hook=hook)
    if sys.argv[3] == "record":
        store.add(published_calibration(), {"k": 1}, dataset_hash="a" * 64, source="dataset", cal_id="crashed")
    else:
        store.set_active("paper-table2")
    """
)


@pytest.mark.parametrize(("step", "what"), [("tmp_written", "record"), ("tmp_written", "active")])
def test_process_killed_between_write_and_rename(tmp_path, step, what):
    """A process that dies between writing the temp file and renaming it leaves the store as it was."""
    store = CalibrationStore.open(tmp_path, "rig1")
    seed_paper_calibrations(store)
    store.set_active(DESIGNED_ID)
    snap = _snapshot(tmp_path)
    r = subprocess.run([sys.executable, "-c", CRASH_SCRIPT, str(tmp_path), step, what], cwd=REPO)
    assert r.returncode == 17
    strays = list(tmp_path.rglob(".tmp-*"))
    assert strays, "the simulated crash should leave a temp file behind"
    reopened = CalibrationStore.open(tmp_path, "rig1")  # cleans the stray temp file
    assert _snapshot(tmp_path) == snap
    assert reopened.active_id() == DESIGNED_ID
    assert not reopened.exists("crashed")
    assert [r.id for r in reopened.list()[0]] == [DESIGNED_ID, PAPER_TABLE2_ID]


def test_seed_paper_calibrations_is_idempotent(tmp_path):
    store = CalibrationStore.open(tmp_path, "rig1")
    assert seed_paper_calibrations(store) == [DESIGNED_ID, PAPER_TABLE2_ID]
    assert seed_paper_calibrations(store) == []
    g = store.get(PAPER_TABLE2_ID).to_geometry()
    assert np.array_equal(g.params, published_calibration().params)
    assert store.get(PAPER_TABLE2_ID).source == "import"


def test_the_designed_record_is_the_rigs_designed_geometry(tmp_path):
    """An eight-string rig's "designed" is its own geometry (what the core runs as designed), Table 1 by default."""
    from stringpose.config import CONFIG_DIR, load_geometry

    eight = CONFIG_DIR / "geometry-table2-plus-2.yaml"
    store = CalibrationStore.open(tmp_path / "eight", "rig1")
    assert seed_paper_calibrations(store, eight) == [DESIGNED_ID, PAPER_TABLE2_ID]
    g = store.get(DESIGNED_ID).to_geometry()
    assert g.n_legs == 8 and np.array_equal(g.params, load_geometry(eight).params)
    six = CalibrationStore.open(tmp_path / "six", "rig1")
    seed_paper_calibrations(six)
    assert np.array_equal(six.get(DESIGNED_ID).to_geometry().params, designed_geometry().params)
