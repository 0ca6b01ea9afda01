"""The versioned calibration store: every calibration is an immutable file; one atomic pointer says which is active.

Layout under the store root (``core.calibration_store``, default ``var/calibrations``)::

    <root>/<rig_id>/calibrations/<id>.json   one record per calibration, written once, never overwritten
    <root>/<rig_id>/datasets/<sha256>.json   the dataset a calibration was solved from (content addressed)
    <root>/<rig_id>/active.json              {"id": ..., "activated_at": ..., "history": [...]}

A record (JSON) holds ``id``, ``created_at`` (ISO 8601 UTC) and ``created_ns``, ``rig_id``,
``dataset_sha256`` (sha256 of the canonical JSON of the dataset, or of the source file for an import),
``source`` ("plan", "dataset", "import"), ``geometry`` (``Geometry.to_dict()``: name, legs B_mm/H_mm/dL_mm),
``report`` (parameters, standard errors, per-leg report, validation: whatever the solver produced) and
``record_sha256``, a checksum of everything else so a damaged file is recognised.

Durability: every file is written to a temporary file in the same directory, flushed and fsync'ed, then linked
into place and the directory fsync'ed. Records use ``os.link`` (atomic, and it refuses to replace an existing
file: a record is never overwritten); the active pointer uses ``os.replace`` (atomic overwrite). A crash at any
step leaves either the old state or the new one, plus at worst a stray ``.tmp-*`` file that readers ignore and
``CalibrationStore.open`` removes.

``load_active_geometry(root, rig_id)`` is a small reader other processes (the core) may use at startup.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import re
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from ..kinematics.geometry import MAX_LEGS, MIN_LEGS, Geometry

SCHEMA_VERSION = 1
ID_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,95}$")
TMP_PREFIX = ".tmp-"
PAPER_TABLE2_ID = "paper-table2"
DESIGNED_ID = "designed"
MAX_HISTORY = 200


class StoreError(Exception):
    """Base of the store's errors (the API maps them to HTTP codes)."""


class UnknownCalibration(StoreError, KeyError):
    """No calibration with that id."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else "unknown calibration"


class CalibrationExists(StoreError):
    """A calibration with that id is already stored (records are never overwritten)."""


class CorruptRecord(StoreError):
    """A stored file does not hold what it claims (checksum, id or schema mismatch)."""


# A hook the tests use to simulate a crash between steps of a write: called with a step name
# ("tmp_written", "linked", "replaced") and the final path; raising from it aborts the write at that point.
FailureHook = Callable[[str, Path], None]


def _no_hook(step: str, path: Path) -> None:
    return None


def canonical_json(obj: Any) -> bytes:
    """Deterministic JSON bytes (sorted keys, no whitespace, NaN refused) used for hashing."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def finite(obj: Any) -> Any:
    """Replace non-finite floats by None, so a job's result or a stored report is valid JSON."""
    if isinstance(obj, dict):
        return {k: finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [finite(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def dataset_sha256(dataset: dict[str, Any]) -> str:
    """sha256 of a dataset's canonical JSON (lists of floats: raw_lengths_mm, poses, ...)."""
    return sha256_hex(canonical_json(dataset))


def fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_tmp(directory: Path, data: bytes) -> Path:
    fd, name = tempfile.mkstemp(prefix=TMP_PREFIX, suffix=".json", dir=directory)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(name)
        raise
    return Path(name)


def write_new_file_atomic(path: Path, data: bytes, hook: FailureHook = _no_hook) -> None:
    """Create ``path`` holding ``data`` atomically; refuse (CalibrationExists) if it already exists.

    temp file + fsync -> link into place (atomic, no overwrite) -> unlink temp -> fsync directory.
    """
    directory = path.parent
    tmp = _write_tmp(directory, data)
    try:
        hook("tmp_written", path)
        try:
            os.link(tmp, path)
        except FileExistsError:
            raise CalibrationExists(
                f"{path.name} already exists in {directory}; records are never overwritten"
            ) from None
        hook("linked", path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
    fsync_dir(directory)


def replace_file_atomic(path: Path, data: bytes, hook: FailureHook = _no_hook) -> None:
    """Replace ``path`` with ``data`` atomically: temp file + fsync -> os.replace -> fsync directory."""
    directory = path.parent
    tmp = _write_tmp(directory, data)
    try:
        hook("tmp_written", path)
        os.replace(tmp, path)
        hook("replaced", path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
    fsync_dir(directory)


def _utc_iso(ns: int) -> str:
    return datetime.fromtimestamp(ns / 1e9, tz=UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def geometry_from_dict(d: dict[str, Any], name: str | None = None) -> Geometry:
    """``{"name", "legs": [{"B_mm", "H_mm", "dL_mm"}] * n}`` (n = 6; 7 or 8 with redundant strings, each with its own
    per-leg parameters) -> Geometry (ValueError says what is wrong)."""
    legs = d.get("legs")
    if not isinstance(legs, list) or not MIN_LEGS <= len(legs) <= MAX_LEGS:
        raise ValueError(f"geometry needs 'legs' with {MIN_LEGS} to {MAX_LEGS} entries, got {legs!r:.200}")
    try:
        base = [[float(a) for a in leg["B_mm"]] for leg in legs]
        helmet = [[float(a) for a in leg["H_mm"]] for leg in legs]
        dl = [float(leg.get("dL_mm", 0.0)) for leg in legs]
        scale = [float(leg.get("length_scale", 1.0)) for leg in legs]  # the paper+scale model's k_i
        guide = [float(leg.get("guide_radius_mm", 0.0)) for leg in legs]  # the guide models' r_i
        axis = [[float(a) for a in leg["guide_axis"]] for leg in legs] if "guide_axis" in legs[0] else None
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise ValueError(f"geometry legs need B_mm [3], H_mm [3], dL_mm: {exc!r}") from None
    return Geometry(
        base, helmet, dl, name=name or str(d.get("name", "unnamed")), length_scale=scale, guide_radius_mm=guide,
        guide_axis_unit=axis,
    )  # fmt: skip


# A record's JSON fields, in the order a record file gives them (``record_sha256``, the checksum of these, follows);
# the REST API's record models are derived from this and the dataclass below (api/models.py).
RECORD_FIELDS = ("schema", "id", "created_at", "created_ns", "rig_id", "dataset_sha256", "source", "geometry", "report",
                 "note")  # fmt: skip


@dataclass(frozen=True)
class CalibrationRecord:
    id: str
    created_at: str
    created_ns: int
    rig_id: str
    dataset_sha256: str
    source: str
    geometry: dict[str, Any]
    report: dict[str, Any]
    note: str = ""
    record_sha256: str = ""
    schema: int = SCHEMA_VERSION

    def body(self) -> dict[str, Any]:
        """The fields the checksum covers (``RECORD_FIELDS``, in order)."""
        return {k: getattr(self, k) for k in RECORD_FIELDS}

    def to_dict(self) -> dict[str, Any]:
        return {**self.body(), "record_sha256": self.record_sha256}

    def summary(self) -> dict[str, Any]:
        """The record without its (possibly large) report."""
        d = self.to_dict()
        d.pop("report")
        return d

    def to_geometry(self) -> Geometry:
        return geometry_from_dict(self.geometry, name=self.id)

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str = "record") -> CalibrationRecord:
        try:
            rec = cls(
                id=str(d["id"]),
                created_at=str(d["created_at"]),
                created_ns=int(d["created_ns"]),
                rig_id=str(d["rig_id"]),
                dataset_sha256=str(d["dataset_sha256"]),
                source=str(d["source"]),
                geometry=dict(d["geometry"]),
                report=dict(d["report"]),
                note=str(d.get("note", "")),
                record_sha256=str(d["record_sha256"]),
                schema=int(d["schema"]),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise CorruptRecord(f"{where}: missing or malformed field ({exc!r})") from None
        if rec.schema != SCHEMA_VERSION:
            raise CorruptRecord(f"{where}: schema {rec.schema} is not supported (this store reads {SCHEMA_VERSION})")
        if sha256_hex(canonical_json(rec.body())) != rec.record_sha256:
            raise CorruptRecord(f"{where}: checksum mismatch, the file was changed or damaged")
        try:
            rec.to_geometry()
        except ValueError as exc:
            raise CorruptRecord(f"{where}: geometry invalid: {exc}") from None
        return rec


class CalibrationStore:
    """The calibrations of one rig. Thread-safe for one process; files are the truth (nothing cached)."""

    def __init__(self, root: str | Path, rig_id: str, hook: FailureHook | None = None) -> None:
        if not ID_PATTERN.match(rig_id):
            raise ValueError(f"rig id {rig_id!r} is not usable as a directory name")
        self.root = Path(root)
        self.rig_id = rig_id
        self.dir = self.root / rig_id
        self.records_dir = self.dir / "calibrations"
        self.datasets_dir = self.dir / "datasets"
        self.active_path = self.dir / "active.json"
        self.hook: FailureHook = hook or _no_hook
        self._lock = threading.RLock()

    @classmethod
    def open(cls, root: str | Path, rig_id: str, hook: FailureHook | None = None) -> CalibrationStore:
        """Create the directories if needed and remove stray temporary files of interrupted writes."""
        store = cls(root, rig_id, hook)
        for d in (store.records_dir, store.datasets_dir):
            d.mkdir(parents=True, exist_ok=True)
        for d in (store.dir, store.records_dir, store.datasets_dir):
            for stray in d.glob(TMP_PREFIX + "*"):
                with contextlib.suppress(FileNotFoundError):
                    stray.unlink()
        return store

    # ------------------------------------------------------------ records
    def _path(self, cal_id: str) -> Path:
        if not ID_PATTERN.match(cal_id):
            raise UnknownCalibration(
                f"calibration id {cal_id!r} is not a valid id (letters, digits, '.', '_', '-'; up to 96 characters)"
            )
        return self.records_dir / f"{cal_id}.json"

    def new_id(self, created_ns: int, dataset_hash: str) -> str:
        stamp = datetime.fromtimestamp(created_ns / 1e9, tz=UTC).strftime("%Y%m%dT%H%M%S")
        base = f"cal-{stamp}-{dataset_hash[:8]}"
        cal_id, k = base, 1
        while (self.records_dir / f"{cal_id}.json").exists():
            k += 1
            cal_id = f"{base}-{k}"
        return cal_id

    def add(
        self,
        geometry: Geometry,
        report: dict[str, Any],
        *,
        dataset_hash: str,
        source: str,
        cal_id: str | None = None,
        note: str = "",
        created_ns: int | None = None,
        dataset: dict[str, Any] | None = None,
    ) -> CalibrationRecord:
        """Store a new calibration (never replaces one). Returns the record written. A geometry with an exit guide
        keeps its radii in its legs (``guide_radius_mm``; the core applies them)."""
        with self._lock:
            created_ns = time.time_ns() if created_ns is None else created_ns
            if cal_id is None:
                cal_id = self.new_id(created_ns, dataset_hash)
            path = self._path(cal_id)
            if path.exists():
                raise CalibrationExists(f"calibration {cal_id!r} already exists; records are never overwritten")
            geo = geometry.with_name(cal_id).to_dict()
            rec = CalibrationRecord(
                id=cal_id,
                created_at=_utc_iso(created_ns),
                created_ns=created_ns,
                rig_id=self.rig_id,
                dataset_sha256=dataset_hash,
                source=source,
                geometry=geo,
                report=report,
                note=note,
            )
            body = rec.body()
            data_bytes = canonical_json(body)  # refuses NaN before anything is written
            rec = CalibrationRecord(**{**body, "record_sha256": sha256_hex(data_bytes)})
            if dataset is not None:
                self.put_dataset(dataset_hash, dataset)
            write_new_file_atomic(path, json.dumps(rec.to_dict(), indent=1, allow_nan=False).encode(), self.hook)
            return rec

    def get(self, cal_id: str) -> CalibrationRecord:
        path = self._path(cal_id)
        try:
            raw = path.read_bytes()
        except FileNotFoundError:
            raise UnknownCalibration(
                f"no calibration {cal_id!r} in the store of rig {self.rig_id!r}; GET /api/v1/calibrations lists them"
            ) from None
        try:
            d = json.loads(raw)
        except ValueError as exc:
            raise CorruptRecord(f"{path}: not valid JSON ({exc})") from None
        rec = CalibrationRecord.from_dict(d, where=str(path))
        if rec.id != cal_id:
            raise CorruptRecord(f"{path}: holds id {rec.id!r}, expected {cal_id!r}")
        return rec

    def exists(self, cal_id: str) -> bool:
        try:
            return self._path(cal_id).exists()
        except UnknownCalibration:
            return False

    def list(self) -> tuple[list[CalibrationRecord], list[str]]:
        """All readable records, oldest first, and a list of problems with unreadable files."""
        records, problems = [], []
        for p in sorted(self.records_dir.glob("*.json")):
            if p.name.startswith(TMP_PREFIX):
                continue
            try:
                records.append(self.get(p.stem))
            except StoreError as exc:
                problems.append(str(exc))
        records.sort(key=lambda r: (r.created_ns, r.id))
        return records, problems

    # ------------------------------------------------------------ datasets
    def put_dataset(self, digest: str, dataset: dict[str, Any]) -> Path:
        path = self.datasets_dir / f"{digest}.json"
        if path.exists():
            return path
        with contextlib.suppress(CalibrationExists):  # a concurrent identical write is fine
            write_new_file_atomic(path, canonical_json(dataset), self.hook)
        return path

    def get_dataset(self, digest: str) -> dict[str, Any]:
        if not re.fullmatch(r"[0-9a-f]{64}", digest):
            raise UnknownCalibration(f"{digest!r} is not a sha256 hex digest")
        path = self.datasets_dir / f"{digest}.json"
        try:
            return json.loads(path.read_bytes())
        except FileNotFoundError:
            raise UnknownCalibration(f"no dataset {digest} stored for rig {self.rig_id!r}") from None

    # ------------------------------------------------------------ active pointer
    def active(self) -> dict[str, Any] | None:
        """The active pointer ``{"id", "activated_at", "activated_ns", "history"}`` or None."""
        try:
            d = json.loads(self.active_path.read_bytes())
        except FileNotFoundError:
            return None
        except ValueError as exc:
            raise CorruptRecord(f"{self.active_path}: not valid JSON ({exc})") from None
        if not isinstance(d, dict) or not isinstance(d.get("id"), str):
            raise CorruptRecord(f"{self.active_path}: expected a map with an 'id'")
        return d

    def active_id(self) -> str | None:
        a = self.active()
        return None if a is None else a["id"]

    def set_active(self, cal_id: str, *, by: str = "api") -> dict[str, Any]:
        """Point ``active`` at an existing calibration (atomic replace). Returns the new pointer."""
        with self._lock:
            self.get(cal_id)  # must exist and be intact
            prev = self.active()
            now = time.time_ns()
            history = list(prev.get("history", [])) if prev else []
            history.append({"id": cal_id, "activated_at": _utc_iso(now), "activated_ns": now, "by": by})
            pointer = {
                "id": cal_id,
                "activated_at": _utc_iso(now),
                "activated_ns": now,
                "previous": prev["id"] if prev else None,
                "history": history[-MAX_HISTORY:],
            }
            replace_file_atomic(self.active_path, json.dumps(pointer, indent=1).encode(), self.hook)
            return pointer

    # ------------------------------------------------------------ seeding
    def seed_geometry(self, cal_id: str, geometry: Geometry, source_file: Path | None, note: str) -> bool:
        """Import a fixed geometry (e.g. paper Table 2) as a calibration if not stored yet. True if written."""
        if self.exists(cal_id):
            return False
        digest = sha256_hex(source_file.read_bytes()) if source_file else sha256_hex(canonical_json(geometry.to_dict()))
        with contextlib.suppress(CalibrationExists):
            self.add(
                geometry,
                {"kind": "import", "source_file": str(source_file) if source_file else None},
                dataset_hash=digest,
                source="import",
                cal_id=cal_id,
                note=note,
            )
            return True
        return False


def seed_paper_calibrations(store: CalibrationStore, designed_file: Path | None = None) -> list[str]:
    """Store the designed geometry (``designed_file``, the rig's ``rig.designed_geometry``: by default Table 1) and
    the published calibration (Table 2) if missing. The designed record is the geometry the core runs as
    "designed": a rig of seven or eight strings has its own, and what reads the record (the console's 3D view, a
    calibration started from it) needs that one, not the six strings of Table 1."""
    from ..config import DESIGNED_GEOMETRY_FILE, PUBLISHED_CALIBRATION_FILE, load_geometry

    designed = Path(designed_file or DESIGNED_GEOMETRY_FILE)
    table1 = designed.resolve() == DESIGNED_GEOMETRY_FILE.resolve()
    note = "paper Table 1, designed, dL = 0" if table1 else f"designed ({designed.name})"
    written = []
    if store.seed_geometry(DESIGNED_ID, load_geometry(designed), designed, note):
        written.append(DESIGNED_ID)
    if store.seed_geometry(
        PAPER_TABLE2_ID,
        load_geometry(PUBLISHED_CALIBRATION_FILE),
        PUBLISHED_CALIBRATION_FILE,
        "paper Table 2, the published calibration",
    ):
        written.append(PAPER_TABLE2_ID)
    return written


def load_active_geometry(root: str | Path, rig_id: str) -> tuple[str, Geometry] | None:
    """(id, Geometry) of the active calibration of ``rig_id`` under ``root``, or None if none is active.

    Raises CorruptRecord / UnknownCalibration when the pointer or its record is damaged or missing.
    """
    store = CalibrationStore(root, rig_id)
    cal_id = store.active_id() if store.active_path.exists() else None
    if cal_id is None:
        return None
    return cal_id, store.get(cal_id).to_geometry()
