"""The control plane (``stringpose api``): FastAPI routes, the jobs (homing, calibration, evaluation) and their
storage, a Zenoh client of the core; the calibration math and the evaluation it runs live in ``calibration``
(README.md here: how it runs)."""
