"""Uploaded calibration datasets: JSON (the Dataset model) or CSV, parsed into a validated Dataset.

CSV: one header line, then one row per pose; ``#`` starts a comment line. Columns (any order, names exact):
``L1_mm .. Ln_mm`` (raw lengths, one per string: n = 6, or 7 or 8 on a rig with redundant strings, none left out),
``x_mm y_mm z_mm`` (translation) and either ``az_rad ay_rad ax_rad`` or ``az_deg ay_deg ax_deg`` (intrinsic ZYX
angles). Extra columns are refused (a typo must not pass silently).
"""

from __future__ import annotations

import csv
import io
import json
import math
import re

from pydantic import ValidationError

from ..kinematics.geometry import MAX_LEGS, MIN_LEGS
from .errors import BadInput, UnsupportedMedia
from .models import Dataset

LENGTH_COLUMN = re.compile(r"L(\d+)_mm")
T_COLUMNS = ["x_mm", "y_mm", "z_mm"]
ANGLE_RAD = ["az_rad", "ay_rad", "ax_rad"]
ANGLE_DEG = ["az_deg", "ay_deg", "ax_deg"]


def length_columns(n: int) -> list[str]:
    """The CSV's raw-length columns of a rig of ``n`` strings: ``L1_mm .. Ln_mm``."""
    return [f"L{i}_mm" for i in range(1, n + 1)]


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


def csv_columns(header: list[str]) -> tuple[list[str], list[str]]:
    """The length and angle columns a CSV header names (BadInput saying what is missing or unexpected): as many
    length columns as the highest ``L<i>_mm`` of the header asks for (six at least, eight at most)."""
    angles = ANGLE_DEG if any(h in ANGLE_DEG for h in header) else ANGLE_RAD
    named = [int(m.group(1)) for h in header if (m := LENGTH_COLUMN.fullmatch(h))]
    n = max([i for i in named if MIN_LEGS <= i <= MAX_LEGS], default=MIN_LEGS)
    lengths = length_columns(n)
    need = lengths + T_COLUMNS + angles
    missing = [c for c in need if c not in header]
    extra = [c for c in header if c not in need]
    if missing or extra or len(set(header)) != len(header):
        hint = ""
        if any(LENGTH_COLUMN.fullmatch(c) for c in missing + extra):
            hint = (
                f"; the length columns are L1_mm .. Ln_mm, one per string of the rig: n = {MIN_LEGS} to {MAX_LEGS}, "
                "none left out"
            )
        raise BadInput(
            f"CSV header {header} is not right: missing {missing}, unexpected {extra}; the columns are "
            f"{lengths + T_COLUMNS} and {ANGLE_RAD} (or {ANGLE_DEG}){hint}"
        )
    return lengths, angles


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
    length_cols, angles = csv_columns(header)
    need = length_cols + T_COLUMNS + angles
    idx = {c: header.index(c) for c in need}
    lengths, poses = [], []
    for k, row in enumerate(reader, start=2):
        if len(row) != len(header):
            raise BadInput(f"CSV data row {k - 1} has {len(row)} fields, the header has {len(header)}")
        try:
            vals = {c: float(row[idx[c]]) for c in need}
        except ValueError as exc:
            raise BadInput(f"CSV data row {k - 1}: {exc}") from None
        lengths.append([vals[c] for c in length_cols])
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
    """The CSV form of a dataset (radians), e.g. to download what a plan recorded: as many length columns as the
    rows have lengths (``L1_mm .. Ln_mm``; six for no rows). ValueError for rows of different lengths."""
    rows = [list(L) for L in raw_lengths_mm]
    n = len(rows[0]) if rows else MIN_LEGS
    if any(len(L) != n for L in rows):
        raise ValueError(f"the dataset's rows have {sorted({len(L) for L in rows})} lengths; one count for every row")
    out = io.StringIO()
    w = csv.writer(out)
    w.writerow(length_columns(n) + T_COLUMNS + ANGLE_RAD)
    for L, X in zip(rows, poses, strict=True):
        w.writerow([repr(float(v)) for v in L + list(X)])
    return out.getvalue()
