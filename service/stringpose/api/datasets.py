"""Uploaded calibration datasets: JSON (the Dataset model) or CSV, parsed into a validated Dataset.

CSV: one header line, then one row per pose; ``#`` starts a comment line. Columns (any order, names exact):
``L1_mm .. L6_mm`` (raw lengths), ``x_mm y_mm z_mm`` (translation) and either ``az_rad ay_rad ax_rad`` or
``az_deg ay_deg ax_deg`` (intrinsic ZYX angles). Extra columns are refused (a typo must not pass silently).
"""

from __future__ import annotations

import csv
import io
import json
import math

from pydantic import ValidationError

from .errors import BadInput, UnsupportedMedia
from .models import Dataset

LENGTH_COLUMNS = [f"L{i}_mm" for i in range(1, 7)]
T_COLUMNS = ["x_mm", "y_mm", "z_mm"]
ANGLE_RAD = ["az_rad", "ay_rad", "ax_rad"]
ANGLE_DEG = ["az_deg", "ay_deg", "ax_deg"]


def validation_message(exc: ValidationError) -> str:
    parts = []
    for e in exc.errors()[:5]:
        loc = ".".join(str(x) for x in e.get("loc", ()) if x != "__root__")
        msg = e.get("msg", "").removeprefix("Value error, ")
        parts.append(f"{loc}: {msg}" if loc else msg)
    return "; ".join(parts)


def dataset_from_json_bytes(data: bytes) -> Dataset:
    try:
        obj = json.loads(data)
    except (ValueError, UnicodeDecodeError, RecursionError) as exc:  # RecursionError: absurdly deep nesting
        raise BadInput(f"the upload is not valid JSON ({type(exc).__name__}: {str(exc)[:200]})") from None
    if isinstance(obj, dict) and "dataset" in obj and len(obj) == 1:
        obj = obj["dataset"]
    try:
        return Dataset.model_validate(obj)
    except ValidationError as exc:
        raise BadInput(f"dataset invalid: {validation_message(exc)}") from None


def dataset_from_csv_bytes(data: bytes) -> Dataset:
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise BadInput(f"the CSV upload is not UTF-8 text ({exc})") from None
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise BadInput("the CSV upload is empty; it needs a header line and one row per pose")
    reader = csv.reader(lines)
    header = [h.strip() for h in next(reader)]
    angles = ANGLE_DEG if any(h in ANGLE_DEG for h in header) else ANGLE_RAD
    need = LENGTH_COLUMNS + T_COLUMNS + angles
    missing = [c for c in need if c not in header]
    extra = [c for c in header if c not in need]
    if missing or extra or len(set(header)) != len(header):
        raise BadInput(
            f"CSV header {header} is not right: missing {missing}, unexpected {extra}; the columns are "
            f"{LENGTH_COLUMNS + T_COLUMNS} and {ANGLE_RAD} (or {ANGLE_DEG})"
        )
    idx = {c: header.index(c) for c in need}
    lengths, poses = [], []
    for k, row in enumerate(reader, start=2):
        if len(row) != len(header):
            raise BadInput(f"CSV data row {k - 1} has {len(row)} fields, the header has {len(header)}")
        try:
            vals = {c: float(row[idx[c]]) for c in need}
        except ValueError as exc:
            raise BadInput(f"CSV data row {k - 1}: {exc}") from None
        lengths.append([vals[c] for c in LENGTH_COLUMNS])
        a = [vals[c] for c in angles]
        if angles is ANGLE_DEG:
            a = [math.radians(v) for v in a]
        poses.append([vals[c] for c in T_COLUMNS] + a)
    try:
        return Dataset(raw_lengths_mm=lengths, poses=poses)
    except ValidationError as exc:
        raise BadInput(f"dataset invalid: {validation_message(exc)}") from None


def dataset_from_upload(data: bytes, content_type: str) -> Dataset:
    ct = (content_type or "").split(";")[0].strip().lower()
    if ct in ("application/json", "text/json"):
        return dataset_from_json_bytes(data)
    if ct in ("text/csv", "application/csv"):
        return dataset_from_csv_bytes(data)
    raise UnsupportedMedia(
        f"uploads must be application/json or text/csv, got Content-Type {content_type!r}",
        content_type=content_type,
    )


def csv_from_dataset(raw_lengths_mm, poses) -> str:
    """The CSV form of a dataset (radians), e.g. to download what a plan recorded."""
    out = io.StringIO()
    w = csv.writer(out)
    w.writerow(LENGTH_COLUMNS + T_COLUMNS + ANGLE_RAD)
    for L, X in zip(raw_lengths_mm, poses, strict=True):
        w.writerow([repr(float(v)) for v in list(L) + list(X)])
    return out.getvalue()
