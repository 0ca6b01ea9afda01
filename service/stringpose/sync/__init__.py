"""Clock sync between the board and a PET scanner's list mode: the code, the edge matching, the offset+drift fit.

Pure (numpy only; no I/O but the mapping's sidecar file, no clock):

* :mod:`.code` -- the pseudo-random pulse code the core drives on a digital output ("sync out"): rising edges at
  seeded random multiples of a unit, so any few seconds of it occur once only.
* :mod:`.match` -- scanner tag times against board edge times: a coarse offset by voting, then an iterative
  nearest-edge match with a robust offset+drift fit (missing and extra tags are left out, never forced).
* :mod:`.mapping` -- the fitted map board ticks -> scanner list-mode ms, its residuals, stored beside the
  recording (``RECORDING.sync.json``).
* :mod:`.edges` -- board edge times from a recording: the sync-out schedule replayed on the samples'
  ``board_ticks``.
"""
