"""CASToR list mode and scanner look-up tables, read and written as CASToR 3.1.1 reads them.

* **List-mode data** (``iDataFilePET::GetEventSpecific``, ``ComputeSizeEvent``): a text header (``.cdh``, lines
  ``key: value``) names the binary data file (``Data filename``) and its ``Number of events``; each event is,
  packed, ``uint32 time (ms)``, then the optional fields the header's flags switch on, in this order --
  ``float32`` attenuation (``Attenuation correction flag``), ``uint8`` kind (``Coincidence kind flag``),
  ``float32`` scatter, random, normalisation (``Scatter``/``Random``/``Normalization correction flag``),
  ``float32`` TOF (``TOF information flag``) -- then ``uint32`` crystal ids c1, c2. Data with more than one line
  per event (``Maximum number of lines per event``), points of interaction or emission points are refused (not
  re-binnable here). The optional per-event values are carried over unchanged: attenuation and normalisation
  belong to the physical detector pair and the path through the head, which the move does not change; a TOF
  difference is measured along the line and moves with it (the ends keep their order).
* **Scanner look-up table** (``iScannerPET::LoadLUT``): ``NAME.lut`` beside the scanner header ``NAME.hscan``,
  per crystal six ``float32``: centre x, y, z (mm), then orientation x, y, z; the crystal count in the header
  (``number of elements``) must match the table's size.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .scanner import Scanner

_OPTIONAL = (  # (header flag, field name, dtype), in the order CASToR reads them
    ("Attenuation correction flag", "atn", "<f4"),
    ("Coincidence kind flag", "kind", "u1"),
    ("Scatter correction flag", "scat", "<f4"),
    ("Random correction flag", "rand", "<f4"),
    ("Normalization correction flag", "norm", "<f4"),
    ("TOF information flag", "tof", "<f4"),
)
_REFUSED = ("POI info flag", "Emission point flag")


class CastorError(ValueError):
    """A CASToR file that cannot be read as asked."""


def read_header(path: Path) -> list[tuple[str, str]]:
    """The header's ``key: value`` lines in order (comments and blank lines as ("", line))."""
    out = []
    for line in Path(path).read_text().splitlines():
        if ":" in line and not line.lstrip().startswith("#"):
            k, v = line.split(":", 1)
            out.append((k.strip(), v.strip()))
        else:
            out.append(("", line))
    return out


def _flag(keys: dict[str, str], name: str) -> bool:
    v = keys.get(name, "0").strip()
    try:
        return int(float(v)) != 0
    except ValueError:
        raise CastorError(f"header key {name!r}: expected 0 or 1, got {v!r}") from None


@dataclass
class ListMode:
    header: list[tuple[str, str]]  # as read (written back with the new data file and count)
    events: np.ndarray  # structured: time (uint32 ms), the optional fields, c1, c2 (uint32)

    @property
    def t_ms(self) -> np.ndarray:
        return self.events["time"]


def event_dtype(keys: dict[str, str]) -> np.dtype:
    fields = [("time", "<u4")]
    fields += [(name, dt) for flag, name, dt in _OPTIONAL if _flag(keys, flag)]
    fields += [("c1", "<u4"), ("c2", "<u4")]
    return np.dtype(fields)  # packed, as CASToR reads it


def read_list_mode(cdh: str | Path) -> ListMode:
    cdh = Path(cdh)
    header = read_header(cdh)
    keys = {k: v for k, v in header if k}
    mode = keys.get("Data mode", "list").strip().lower()
    if mode not in ("list", "list-mode", "listmode", "0"):
        raise CastorError(f"{cdh}: 'Data mode: {keys.get('Data mode')}' -- only list-mode data can be corrected")
    if int(float(keys.get("Maximum number of lines per event", "1"))) != 1:
        raise CastorError(f"{cdh}: more than one line per event (compressed data) cannot be re-binned here")
    for k in _REFUSED:
        if _flag(keys, k):
            raise CastorError(f"{cdh}: '{k}' is set: such events are not re-binned here")
    if "Data filename" not in keys or "Number of events" not in keys:
        raise CastorError(f"{cdh}: the header needs 'Data filename' and 'Number of events'")
    data = Path(keys["Data filename"])
    if not data.is_absolute():
        data = cdh.parent / data
    dt = event_dtype(keys)
    n = int(keys["Number of events"])
    size = data.stat().st_size
    if size != n * dt.itemsize:
        raise CastorError(
            f"{data}: {size} bytes, but {n} events of {dt.itemsize} bytes are {n * dt.itemsize} (CASToR's own "
            "check, iDataFilePET::CheckFileSizeConsistency)"
        )
    return ListMode(header, np.fromfile(data, dtype=dt, count=n))


def write_list_mode(cdh: str | Path, header: list[tuple[str, str]], events: np.ndarray) -> list[Path]:
    """Write ``cdh`` and its data file ``cdh`` with ``.cdf`` (named in the header by its file name, beside it)."""
    cdh = Path(cdh)
    cdf = cdh.with_suffix(".cdf")
    seen = set()
    lines = []
    for k, v in header:
        if k == "Data filename":
            v = cdf.name
        elif k == "Number of events":
            v = str(len(events))
        if k:
            seen.add(k)
            lines.append(f"{k}: {v}")
        else:
            lines.append(v)
    if "Data filename" not in seen:
        lines.insert(0, f"Data filename: {cdf.name}")
    if "Number of events" not in seen:
        lines.insert(1, f"Number of events: {len(events)}")
    tmp = cdf.with_name(f".{cdf.name}.partial")
    try:
        np.ascontiguousarray(events).tofile(tmp)
        tmp.replace(cdf)
    finally:
        tmp.unlink(missing_ok=True)
    tmp = cdh.with_name(f".{cdh.name}.partial")
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(cdh)
    return [cdh, cdf]


def read_scanner(path: str | Path) -> Scanner:
    """A scanner from CASToR's ``NAME.hscan`` (+ ``NAME.lut`` beside it) or the ``.lut`` itself."""
    path = Path(path)
    lut = path.with_suffix(".lut")
    hscan = path.with_suffix(".hscan")
    if not lut.exists():
        raise CastorError(f"{lut}: no look-up table (CASToR reads NAME.lut beside NAME.hscan)")
    raw = np.fromfile(lut, dtype="<f4")
    if raw.size % 6:
        raise CastorError(f"{lut}: {raw.size} floats is not six per crystal")
    table = raw.reshape(-1, 6).astype(np.float64)
    name = lut.stem
    if hscan.exists():
        keys = {k.lower(): v for k, v in read_header(hscan) if k}
        n = keys.get("number of elements")
        if n is not None and int(float(n)) != len(table):
            raise CastorError(f"{hscan}: number of elements {n}, but {lut} holds {len(table)} crystals")
        name = keys.get("scanner name", name)
    return Scanner.from_positions(table[:, :3], name=name)


def write_scanner(base: str | Path, scanner: Scanner, crystal_mm: tuple[float, float, float]) -> list[Path]:
    """``BASE.hscan`` and ``BASE.lut`` for a cylinder (orientation: radially outwards). ``crystal_mm``: depth,
    transaxial, axial size."""
    base = Path(base)
    p = scanner.positions_mm
    o = np.zeros_like(p)
    r = np.hypot(p[:, 0], p[:, 1])
    o[:, 0], o[:, 1] = p[:, 0] / r, p[:, 1] / r
    np.hstack([p, o]).astype("<f4").tofile(base.with_suffix(".lut"))
    n = len(p)
    base.with_suffix(".hscan").write_text(
        f"modality: PET\nscanner name: {base.name}\nnumber of elements: {n}\nnumber of layers: 1\n"
        f"number of crystals in layer: {n}\ncrystals size depth: {crystal_mm[0]:g}\n"
        f"crystals size trans: {crystal_mm[1]:g}\ncrystals size axial: {crystal_mm[2]:g}\n"
        f"scanner radius: {scanner.radius_mm:g}\n"
    )
    return [base.with_suffix(".hscan"), base.with_suffix(".lut")]


def new_header(scanner_name: str, n_events: int, duration_s: float, start_s: float = 0.0) -> list[tuple[str, str]]:
    """A minimal list-mode header (the phantom's): PET, list mode, no optional fields."""
    return [
        ("Scanner name", scanner_name),
        ("Data filename", ""),
        ("Number of events", str(n_events)),
        ("Data mode", "list-mode"),
        ("Data type", "PET"),
        ("Start time (s)", f"{start_s:g}"),
        ("Duration (s)", f"{duration_s:g}"),
    ]
