"""The service's errors, and the one table that maps every error class to an HTTP answer.

Services raise these (and the core raises :class:`calib_core.errors.HybridCalError`); nothing but
:func:`http_error` decides the status. Every 4xx body is ``{"detail", "code", "error"}``:
``detail`` a sentence that says what to do (or pydantic's reasons for a malformed request),
``code`` a stable identifier other tools may branch on, ``error`` the class that was raised.
Lookup walks the class's MRO, so the most specific entry wins.
"""

from __future__ import annotations

from calib_core.errors import ConvergenceError, HybridCalError, IdentifiabilityError, InputError, ReachError


class ServiceError(Exception):
    """A request the service refuses on purpose (the message says why and what to do)."""


class Unauthorized(ServiceError):
    """No bearer token, or one that is unknown or revoked."""


class Forbidden(ServiceError):
    """The token's role may not do this."""


class NotFound(ServiceError):
    """An id (session, pose, region, result) that does not exist."""


class Conflict(ServiceError):
    """Refused in the current state of the robot or the data."""


class ModeRefused(Conflict):
    """The supervisor refused a mode request (its reason is the message)."""


class Busy(Conflict):
    """Another operation that cannot overlap is in progress (a capture, a write race)."""


class CaptureInterrupted(Conflict):
    """The mode changed while a capture planned or moved: the robot was held."""


class CaptureTimeout(Conflict):
    """The robot did not reach a capture pose in time."""


class BoardNotMeasured(Conflict):
    """A valid capture whose stereo pair shows no measurable board: the world, not the request."""


class CameraUnavailable(Conflict):
    """The camera delivers no frames."""


class ViewerUnavailable(Conflict):
    """The service runs without the 3D viewer."""


class PointerNotCalibrated(Conflict):
    """The tracked pointer has no tip offset yet: it needs a pivot calibration first."""


class PointerNotVisible(Conflict):
    """The stereo camera does not see the pointer's board (out of view, covered, edge-on)."""


#: error class → (HTTP status, stable code). The order does not matter: the MRO decides.
ERROR_TABLE: dict[type[Exception], tuple[int, str]] = {
    Unauthorized: (401, "unauthorized"),
    Forbidden: (403, "forbidden"),
    NotFound: (404, "not_found"),
    Conflict: (409, "conflict"),
    ModeRefused: (409, "mode_refused"),
    Busy: (409, "busy"),
    CaptureInterrupted: (409, "capture_interrupted"),
    CaptureTimeout: (409, "capture_timeout"),
    BoardNotMeasured: (409, "board_not_measured"),
    CameraUnavailable: (409, "camera_unavailable"),
    ViewerUnavailable: (409, "viewer_unavailable"),
    PointerNotCalibrated: (409, "pointer_not_calibrated"),
    PointerNotVisible: (409, "pointer_not_visible"),
    HybridCalError: (422, "calibration_error"),
    InputError: (422, "invalid_input"),
    ReachError: (422, "unreachable"),
    IdentifiabilityError: (422, "not_identifiable"),
    ConvergenceError: (422, "not_converged"),
}

#: Codes of the answers no service raises: the framework's own (routing, body parsing, limits).
STATUS_CODES = {
    400: "bad_request",
    401: "unauthorized",
    403: "forbidden",
    404: "not_found",
    405: "method_not_allowed",
    409: "conflict",
    413: "body_too_large",
    422: "invalid_request",
}


def http_error(exc: Exception) -> tuple[int, str] | None:
    """``(status, code)`` for an error class of the table (its nearest listed ancestor), else None."""
    for cls in type(exc).__mro__:
        if cls in ERROR_TABLE:
            return ERROR_TABLE[cls]
    return None
