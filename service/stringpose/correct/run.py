"""`stringpose correct` without its command line: a list-mode file and a recording in, the corrected list mode and
a report out (``correct_castor``, ``correct_petsird``). What is done to each event is ``events.py``; the pose at
its time is ``poses.py`` (the recording on the scanner's clock, as the export reads it).

Events with no pose (``NO_POSE``: a gap in the recording longer than ``max_interp_ms``, or outside it) are, as
asked by ``invalid``: ``"drop"`` -- left out of the output, counted in the report; ``"separate"`` -- written,
uncorrected, to a second file beside the output (``OUT.no-pose.cdh`` / ``OUT.no-pose.petsird``), so nothing is
lost and nothing is corrected with an invented pose. Events whose moved line leaves the scanner are counted (per
frame in the report) and not written: they cannot be binned. Nothing is overwritten without ``overwrite``; a
failure leaves no output (temporary names, renamed at the end).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..export.options import ExportOptions
from . import castor_lm, petsird_lm
from .events import CORRECTED, LEFT_SCANNER, NO_POSE, move_events, per_frame
from .poses import PoseTrack, track_from_recording

INVALID_CHOICES = ("drop", "separate")


class CorrectError(ValueError):
    """The correction cannot be made as asked (nothing is written)."""


@dataclass
class CorrectOptions:
    export: ExportOptions = field(default_factory=ExportOptions)  # the mapping, registration, frames
    max_interp_ms: float = 5.0  # interpolate the pose between valid samples at most this far apart
    invalid: str = "drop"
    frame_ms: float = 1000.0  # the report's frames
    overwrite: bool = False


def _check_out(paths: list[Path], options: CorrectOptions) -> None:
    for p in paths:
        if p.exists() and not options.overwrite:
            raise CorrectError(f"{p} exists; pass --force to overwrite it")
        if not p.parent.exists():
            raise CorrectError(f"{p.parent} does not exist")


def _track(recording: str | Path, options: CorrectOptions) -> PoseTrack:
    if options.invalid not in INVALID_CHOICES:
        raise CorrectError(f"invalid={options.invalid!r}: one of {', '.join(INVALID_CHOICES)}")
    if not options.max_interp_ms > 0:
        raise CorrectError("max_interp_ms must be > 0")
    try:
        return track_from_recording(recording, options.export)
    except ValueError as e:
        raise CorrectError(str(e)) from None


def _report(fmt, inputs, outputs, track, t_ms, status, options, **kw) -> dict[str, Any]:
    n = len(status)
    corr = int((status == CORRECTED).sum())
    nop = int((status == NO_POSE).sum())
    left = int((status == LEFT_SCANNER).sum())
    return {
        "format": fmt,
        "inputs": [str(p) for p in inputs],
        "outputs": [str(p) for p in outputs],
        "clock": track.clock,
        "events": n,
        "corrected": corr,
        "no_pose": nop,
        "no_pose_share": nop / n if n else 0.0,
        "no_pose_handling": options.invalid,
        "left_scanner": left,
        "left_scanner_share": left / (corr + left) if corr + left else 0.0,
        "interpolation": f"linear between valid samples at most {options.max_interp_ms:g} ms apart; longer "
        "gaps have no pose",
        "pose_intervals": len(track.valid_intervals(options.max_interp_ms)),
        "reference_T_scanner_helmet": np.round(track.reference, 6).tolist(),
        "frames": per_frame(t_ms, status, options.frame_ms),
        "bytes": sum(Path(p).stat().st_size for p in outputs),
        **kw,
    }


def correct_castor(cdh: str | Path, recording: str | Path, scanner: str | Path, out: str | Path,
                   options: CorrectOptions) -> dict[str, Any]:  # fmt: skip
    """CASToR list mode ``cdh`` (its scanner's ``.hscan``/``.lut`` at ``scanner``) -> ``out`` (.cdh + .cdf)."""
    out = Path(out).with_suffix(".cdh")
    apart = out.with_name(out.stem + ".no-pose.cdh")
    outs = [out, out.with_suffix(".cdf")] + ([apart, apart.with_suffix(".cdf")] if options.invalid == "separate"
                                             else [])  # fmt: skip
    _check_out(outs, options)
    track = _track(recording, options)
    try:
        sc = castor_lm.read_scanner(scanner)
        lm = castor_lm.read_list_mode(cdh)
    except (castor_lm.CastorError, ValueError, OSError) as e:
        raise CorrectError(str(e)) from None
    ev = lm.events
    if len(ev) and int(max(ev["c1"].max(), ev["c2"].max())) >= sc.n_crystals_total:
        raise CorrectError(f"{cdh}: crystal ids beyond the scanner's {sc.n_crystals_total} crystals")
    t = ev["time"].astype(np.float64) + 0.5  # an event stamped ms k happened in [k, k + 1)
    mv = move_events(sc, track, t, ev["c1"].astype(np.int64), ev["c2"].astype(np.int64),
                     max_interp_ms=options.max_interp_ms)  # fmt: skip
    good = mv.status == CORRECTED
    new = ev[good].copy()
    new["c1"], new["c2"] = mv.c1[good], mv.c2[good]
    written = castor_lm.write_list_mode(out, lm.header, new)
    if options.invalid == "separate":
        written += castor_lm.write_list_mode(apart, lm.header, ev[mv.status == NO_POSE])
    return _report("castor", [cdh, scanner, recording], written, track, t, mv.status, options)


def correct_petsird(path: str | Path, recording: str | Path, out: str | Path,
                    options: CorrectOptions) -> dict[str, Any]:  # fmt: skip
    """PETSIRD list mode ``path`` (its header carries the scanner) -> ``out``."""
    out = Path(out)
    apart = out.with_name(out.stem + ".no-pose" + out.suffix)
    outs = [out] + ([apart] if options.invalid == "separate" else [])
    _check_out(outs, options)
    track = _track(recording, options)
    try:
        s = petsird_lm.read_stream(path)
        g = petsird_lm.geometry(s.header)
    except (petsird_lm.PetsirdError, ValueError, OSError) as e:
        raise CorrectError(str(e)) from None
    mv = move_events(g.scanner, track, s.t_ms, s.c1, s.c2, max_interp_ms=options.max_interp_ms, ordered=True)
    # the ends swapped: the energy indices go with their ends, a TOF index is mirrored
    e1 = np.where(mv.swapped, s.e2, s.e1)
    e2 = np.where(mv.swapped, s.e1, s.e2)
    tof = np.where(mv.swapped, g.n_tof - 1 - s.tof, s.tof)
    good = mv.status == CORRECTED
    petsird_lm.write_stream(out, s, good, mv.c1, mv.c2, e1, e2, tof)
    written = [out]
    if options.invalid == "separate":
        nop = mv.status == NO_POSE
        petsird_lm.write_stream(apart, s, nop, s.c1, s.c2, s.e1, s.e2, s.tof)
        written.append(apart)
    return _report("petsird", [path, recording], written, track, s.t_ms, mv.status, options,
                   longest_event_block_ms=s.longest_block_ms)  # fmt: skip
