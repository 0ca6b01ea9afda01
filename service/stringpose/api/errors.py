"""Domain errors of the control plane and their HTTP status codes (mapped by exception handlers in app.py).

Every message says what was wrong, with the value, and what to do.
"""

from __future__ import annotations

from ..calibration.store import CalibrationExists, CorruptRecord, StoreError, UnknownCalibration


class ApiError(Exception):
    """Base: ``status`` is the HTTP code, ``code`` a stable machine-readable word."""

    status = 400
    code = "bad_request"

    def __init__(self, message: str, **detail: object) -> None:
        super().__init__(message)
        self.message = message
        self.detail = detail


class BadInput(ApiError):
    status = 422
    code = "invalid_input"


class NotFound(ApiError):
    status = 404
    code = "not_found"


class Conflict(ApiError):
    """The rig is busy (another job) or in the wrong state (not homed, homing mode)."""

    status = 409
    code = "conflict"


class PayloadTooLarge(ApiError):
    status = 413
    code = "payload_too_large"


class UnsupportedMedia(ApiError):
    status = 415
    code = "unsupported_media_type"


class CoreUnavailable(ApiError):
    """The core does not answer (no liveliness token, a command timed out)."""

    status = 503
    code = "core_unavailable"


class CoreRefused(ApiError):
    """The core answered a command with ok = false."""

    status = 502
    code = "core_refused"


class PositionerUnavailable(ApiError):
    status = 503
    code = "positioner_unavailable"


class Unauthorized(ApiError):
    status = 401
    code = "unauthorized"


class JobFailed(Exception):
    """Raised inside a job: ends it as failed with this message (not an HTTP error)."""


class CoreLost(JobFailed):
    """The core went away (liveliness token deleted) or restarted while a job was running."""


def status_of_store_error(exc: StoreError) -> tuple[int, str]:
    if isinstance(exc, UnknownCalibration):
        return 404, "not_found"
    if isinstance(exc, CalibrationExists):
        return 409, "exists"
    if isinstance(exc, CorruptRecord):
        return 500, "corrupt_record"
    return 500, "store_error"
