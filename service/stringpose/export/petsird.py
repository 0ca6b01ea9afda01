"""``--to petsird``: the motion as a PETSIRD stream (the ``petsird`` package's binary writer).

PETSIRD has no head-motion block. We write ``GantryMovementTimeBlock``s: the ring relative to the head, so the
reconstruction, which applies each block's transforms to the detector coordinates, works in the head's frame
(at the reference, the first motion frame) and needs nothing else to correct the motion. An
``ExternalSignalTimeBlock`` carries only numbers with no declared meaning (type ``otherMotionSignal``): a reader
would have to be told out of band that six values are a pose, in which frame, and in which direction.

Each block: ``time_interval`` = the motion frame's [start, stop) in whole ms since the start of acquisition on
the scanner's clock (PETSIRD's uint32 ms: frames wholly before 0 are left out and counted, one under way at 0
starts at 0), ``transforms`` = one
``RigidTransformation`` (3x4, mm) per module type (``--petsird-module-types``, default 1; the ring moves as one
body), each ``inv(M)`` (export/transforms.py). Gaps (invalid or missing samples) have no block; they are in the
report. The header's scanner is a stub (``model_name`` "stringpose motion stream", no geometry): merge the blocks
into the scanner's own PETSIRD stream, whose header describes the detectors.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .options import ExportError, ExportOptions, ExportReport, check_out, frames_of, gap_dicts, motion, prepare, report
from .transforms import invert

MODEL_NAME = "stringpose motion stream"


def write(recording: str | Path, out: str | Path, options: ExportOptions) -> ExportReport:
    try:
        import petsird
    except ImportError as e:  # pragma: no cover - petsird is a core dependency
        raise ExportError(f"--to petsird needs the petsird package ({e})") from None
    out = check_out(out, options)
    p = prepare(recording, options)
    frames, gaps = frames_of(p, options)
    G = invert(motion(frames))
    blocks = []
    before = 0
    for f, g in zip(frames, G, strict=True):
        start, stop = int(round(f.start_ms)), int(round(f.stop_ms))
        if stop <= 0 or stop > 0xFFFFFFFF:  # wholly before the acquisition's start (or past uint32 ms)
            before += 1
            continue
        start = max(start, 0)  # a frame under way when the acquisition started: from 0
        tr = petsird.RigidTransformation(matrix=g[:3].astype(np.float32))
        blocks.append(
            petsird.TimeBlock.GantryMovementTimeBlock(
                petsird.GantryMovementTimeBlock(
                    time_interval=petsird.TimeInterval(start=start, stop=max(stop, start)),
                    transforms=[tr] * options.petsird_module_types,
                )
            )
        )
    header = petsird.Header(scanner=petsird.ScannerInformation(model_name=MODEL_NAME))
    tmp = out.with_name(f".{out.name}.partial")
    try:
        with petsird.BinaryPETSIRDWriter(str(tmp)) as w:
            w.write_header(header)
            w.write_time_blocks(blocks)
        tmp.replace(out)
    finally:
        tmp.unlink(missing_ok=True)
    return report("petsird", [out], p, options, frames=len(blocks), gaps=gap_dicts(gaps), before_acquisition=before)
