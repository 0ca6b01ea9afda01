"""PETSIRD list mode (the ``petsird`` package, 0.12): the scanner's crystal table from its header, the coincidences
of its event time blocks, and a header for a cylinder (the phantom's).

* **Crystals** (``petsird/helpers``: ``expand_detection_bin``, ``get_detecting_box``): one module type; a
  detection bin is ``(module * n_elements + element) * n_energy + energy``, and the element's centre is the
  module's transform after the element's applied to the centre of its box (the mean of its eight corners). The
  crystal id here is ``module * n_elements + element``; the energy index is kept as it was.
* **Events**: each ``EventTimeBlock``'s prompts (and delayeds, moved the same way) ``[0][0]``, every event
  dated at its block's middle (PETSIRD dates events only by their block: the report gives the longest block);
  PETSIRD requires ``detection_bins[0] >= detection_bins[1]`` within one module type, so a re-binned pair is put
  in that order, and its TOF index mirrored when the ends swap. Every other time block (gantry, bed, external
  signals, dead time, singles histograms) is written back unchanged, in place.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .scanner import Scanner


class PetsirdError(ValueError):
    """A PETSIRD stream this correction cannot handle."""


def _petsird():
    import petsird

    return petsird


@dataclass
class Geometry:
    scanner: Scanner
    n_energy: int
    n_tof: int


def geometry(header) -> Geometry:
    sg = header.scanner.scanner_geometry
    if len(sg.replicated_modules) != 1:
        raise PetsirdError(f"{len(sg.replicated_modules)} module types: one is supported")
    rep = sg.replicated_modules[0]
    els = rep.object.detecting_elements
    corners = np.array([c.c for c in els.object.shape.corners], dtype=np.float64)
    centre = np.append(corners.mean(axis=0), 1.0)
    E = np.stack([np.vstack([t.matrix.astype(np.float64), [0, 0, 0, 1]]) for t in els.transforms])
    Mo = np.stack([np.vstack([t.matrix.astype(np.float64), [0, 0, 0, 1]]) for t in rep.transforms])
    pos = np.einsum("mij,ejk,k->mei", Mo, E, centre)[..., :3].reshape(-1, 3)
    n_energy = header.scanner.event_energy_bin_edges[0].number_of_bins()
    try:
        n_tof = header.scanner.tof_bin_edges[0][0].number_of_bins()
    except (IndexError, AttributeError):
        n_tof = 1
    return Geometry(Scanner.from_positions(pos, name=header.scanner.model_name), n_energy, max(1, n_tof))


def cylinder_header(scanner_rings: int, scanner_crystals: int, radius_mm: float, pitch_mm: float,
                    name: str = "stringpose phantom cylinder", depth_mm: float = 10.0):  # fmt: skip
    """A PETSIRD header for the regular cylinder of ``correct.scanner.cylinder_scanner`` with the same crystal
    ids: module = ring (translated along z), element = crystal ``k`` of the ring (rotated to angle
    ``2 pi k / n``, centred at ``radius_mm``); one energy window, no TOF."""
    petsird = _petsird()
    from petsird.helpers.create import initialize_scanner_information_dimensions

    w = 2 * np.pi * radius_mm / scanner_crystals
    h = np.array([depth_mm / 2, w / 2, pitch_mm / 2])
    corners = [petsird.Coordinate(c=(np.array(s) * h).astype(np.float32))
               for s in ((-1, -1, -1), (-1, -1, 1), (-1, 1, 1), (-1, 1, -1),
                         (1, -1, -1), (1, -1, 1), (1, 1, 1), (1, 1, -1))]  # fmt: skip
    crystal = petsird.BoxSolidVolume(shape=petsird.BoxShape(corners=corners), material_id=0)
    elements = petsird.ReplicatedBoxSolidVolume(object=crystal)
    for k in range(scanner_crystals):
        a = 2 * np.pi * k / scanner_crystals
        m = np.array([[np.cos(a), -np.sin(a), 0, radius_mm * np.cos(a)],
                      [np.sin(a), np.cos(a), 0, radius_mm * np.sin(a)], [0, 0, 1, 0]], dtype=np.float32)  # fmt: skip
        elements.transforms.append(petsird.RigidTransformation(matrix=m))
    module = petsird.DetectorModule(detecting_elements=elements)
    rep = petsird.ReplicatedDetectorModule(object=module)
    for r in range(scanner_rings):
        z = (r - (scanner_rings - 1) / 2) * pitch_mm
        m = np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, z]], dtype=np.float32)
        rep.transforms.append(petsird.RigidTransformation(matrix=m))
    info = petsird.ScannerInformation(model_name=name,
                                      scanner_geometry=petsird.ScannerGeometry(replicated_modules=[rep]))  # fmt: skip
    initialize_scanner_information_dimensions(info, 1, False, False)
    info.event_energy_bin_edges[0] = petsird.BinEdges(edges=np.array([430.0, 650.0], dtype=np.float32))
    info.tof_bin_edges[0][0] = petsird.BinEdges(edges=np.array([-2 * radius_mm, 2 * radius_mm], dtype=np.float32))
    info.tof_resolution[0][0] = 1e4
    info.energy_resolution_at_511[0] = 0.1
    info.prompt_event_policy = petsird.CoincidencePolicy.REJECT_HIGHER_MULTIPLES
    info.single_event_policy = petsird.SingleEventPolicy.NONE
    info.delayed_event_policy = petsird.CoincidencePolicy.NONE
    info.triple_event_policy = petsird.TripleEventPolicy.NONE
    info.quadruple_event_policy = petsird.QuadrupleEventPolicy.NONE
    return petsird.Header(scanner=info)


def write_events(path: str | Path, header, t_ms: np.ndarray, c1: np.ndarray, c2: np.ndarray,
                 block_ms: int = 1) -> None:  # fmt: skip
    """Prompt events (crystal ids, energy index 0, TOF index 0) in event time blocks of ``block_ms`` whole ms
    (each event in the block holding its time); pairs put in PETSIRD's order."""
    petsird = _petsird()
    t = np.asarray(t_ms)
    hi, lo = np.maximum(c1, c2), np.minimum(c1, c2)
    g = geometry(header)
    k = np.floor(t / block_ms).astype(np.int64)
    with petsird.BinaryPETSIRDWriter(str(path)) as w:
        w.write_header(header)
        w.write_time_blocks(_blocks(petsird, k, hi * g.n_energy, lo * g.n_energy, None, block_ms))


def _blocks(petsird, k, b1, b2, tof, block_ms):
    starts = np.nonzero(np.r_[True, np.diff(k) != 0])[0]
    ends = np.r_[starts[1:], len(k)]
    for a, b in zip(starts, ends, strict=True):
        tz = np.zeros(b - a, dtype=np.int64) if tof is None else tof[a:b]
        ev = [
            petsird.CoincidenceEvent(detection_bins=[int(x), int(y)], tof_idx=int(z))
            for x, y, z in zip(b1[a:b], b2[a:b], tz, strict=True)
        ]
        start = int(k[a]) * block_ms
        yield petsird.TimeBlock.EventTimeBlock(
            petsird.EventTimeBlock(
                time_interval=petsird.TimeInterval(start=start, stop=start + block_ms), prompt_events=[[ev]]
            )  # fmt: skip
        )


@dataclass
class Stream:
    header: object
    blocks: list  # every time block as read
    # the coincidences, flattened: block index, kind (0 prompt, 1 delayed), index in its list, time, bins, tof
    block: np.ndarray
    kind: np.ndarray
    t_ms: np.ndarray
    c1: np.ndarray
    c2: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    tof: np.ndarray
    longest_block_ms: float


def read_stream(path: str | Path) -> Stream:
    petsird = _petsird()
    with petsird.BinaryPETSIRDReader(str(path)) as r:
        header = r.read_header()
        blocks = list(r.read_time_blocks())
    g = geometry(header)
    cols: dict[str, list] = {k: [] for k in ("block", "kind", "t", "b1", "b2", "tof")}
    longest = 0.0
    for i, b in enumerate(blocks):
        if not isinstance(b, petsird.TimeBlock.EventTimeBlock):
            continue
        v = b.value
        mid = 0.5 * (v.time_interval.start + v.time_interval.stop)
        longest = max(longest, float(v.time_interval.stop - v.time_interval.start))
        for kind, lists in ((0, v.prompt_events), (1, v.delayed_events)):
            if not lists:
                continue
            if len(lists) != 1 or len(lists[0]) != 1:
                raise PetsirdError("events between module types: one module type is supported")
            for e in lists[0][0]:
                cols["block"].append(i)
                cols["kind"].append(kind)
                cols["t"].append(mid)
                cols["b1"].append(e.detection_bins[0])
                cols["b2"].append(e.detection_bins[1])
                cols["tof"].append(e.tof_idx)
    b1 = np.asarray(cols["b1"], dtype=np.int64)
    b2 = np.asarray(cols["b2"], dtype=np.int64)
    return Stream(header, blocks, np.asarray(cols["block"], dtype=np.int64), np.asarray(cols["kind"], np.int8),
                  np.asarray(cols["t"], dtype=np.float64), b1 // g.n_energy, b2 // g.n_energy, b1 % g.n_energy,
                  b2 % g.n_energy, np.asarray(cols["tof"], dtype=np.int64), longest)  # fmt: skip


def write_stream(path: str | Path, s: Stream, keep: np.ndarray, c1: np.ndarray, c2: np.ndarray,
                 e1: np.ndarray, e2: np.ndarray, tof: np.ndarray) -> None:  # fmt: skip
    """``s`` written back with the kept events' new pairs (in their blocks, in their order); every other block
    unchanged."""
    petsird = _petsird()
    g = geometry(s.header)
    b1 = c1 * g.n_energy + e1
    b2 = c2 * g.n_energy + e2
    by_block: dict[tuple[int, int], list] = {}
    for i in np.nonzero(keep)[0]:
        by_block.setdefault((int(s.block[i]), int(s.kind[i])), []).append(
            petsird.CoincidenceEvent(detection_bins=[int(b1[i]), int(b2[i])], tof_idx=int(tof[i]))
        )
    out = []
    for i, b in enumerate(s.blocks):
        if isinstance(b, petsird.TimeBlock.EventTimeBlock):
            v = copy.copy(b.value)
            if v.prompt_events:
                v.prompt_events = [[by_block.get((i, 0), [])]]
            if v.delayed_events:
                v.delayed_events = [[by_block.get((i, 1), [])]]
            out.append(petsird.TimeBlock.EventTimeBlock(v))
        else:
            out.append(b)
    tmp = Path(path).with_name(f".{Path(path).name}.partial")
    try:
        with petsird.BinaryPETSIRDWriter(str(tmp)) as w:
            w.write_header(s.header)
            w.write_time_blocks(out)
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)
