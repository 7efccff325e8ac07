"""HTTP-side errors, and the one table from an error's code to its HTTP status: together with
the engine's HeatskinError they map to JSON in one handler (`service.app`)."""

from worker.errors import HeatskinError, InvalidAsset, LimitExceeded, UnsupportedFormat
from worker.storage import StoreUnavailable


class NotFound(HeatskinError):
    code = "not_found"


class Conflict(HeatskinError):
    code = "not_ready"


class Gone(HeatskinError):
    code = "expired"


class Unauthorized(HeatskinError):
    code = "unauthorized"


class TooLarge(HeatskinError):
    code = "too_large"


class BodyStalled(HeatskinError):
    code = "request_timeout"


class BadRequest(HeatskinError):
    code = "bad_request"


class Unprocessable(HeatskinError):
    code = "invalid_params"


class RateLimited(HeatskinError):
    code = "rate_limited"

    def __init__(self, message: str, retry_after_s: int) -> None:
        super().__init__(message)
        self.retry_after_s = retry_after_s


HTTP_STATUS = {
    InvalidAsset.code: 422,
    UnsupportedFormat.code: 415,
    LimitExceeded.code: 413,
    NotFound.code: 404,
    Conflict.code: 409,
    Gone.code: 410,
    Unauthorized.code: 401,
    TooLarge.code: 413,
    BodyStalled.code: 408,
    BadRequest.code: 400,
    Unprocessable.code: 422,
    RateLimited.code: 429,
    StoreUnavailable.code: 503,
}
"""Each error code's HTTP status; a code not listed is a 400."""


def http_status(exc: HeatskinError) -> int:
    return HTTP_STATUS.get(exc.code, 400)
