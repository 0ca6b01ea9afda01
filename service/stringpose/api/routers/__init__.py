"""One router per concern: health, status, homing, calibrations, evaluations, jobs, metrics."""
