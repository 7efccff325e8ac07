"""HTTP-side errors; together with the engine's HeatskinError they map to JSON in one handler."""

from worker.errors import HeatskinError


class NotFound(HeatskinError):
    code = "not_found"
    http_status = 404


class Conflict(HeatskinError):
    code = "not_ready"
    http_status = 409


class Gone(HeatskinError):
    code = "expired"
    http_status = 410


class Unauthorized(HeatskinError):
    code = "unauthorized"
    http_status = 401


class TooLarge(HeatskinError):
    code = "too_large"
    http_status = 413


class BodyStalled(HeatskinError):
    code = "request_timeout"
    http_status = 408


class BadRequest(HeatskinError):
    code = "bad_request"
    http_status = 400


class Unprocessable(HeatskinError):
    code = "invalid_params"
    http_status = 422


class RateLimited(HeatskinError):
    code = "rate_limited"
    http_status = 429

    def __init__(self, message: str, retry_after_s: int) -> None:
        super().__init__(message)
        self.retry_after_s = retry_after_s
