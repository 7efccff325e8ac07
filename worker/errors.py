"""Errors that carry a stable code and a message a user can act on.

The engine knows nothing of HTTP: the service maps codes to statuses in one place
(`service.errors.HTTP_STATUS`), the CLI prints the message, and a failed job stores both.
"""

from typing import Any


def first_error(exc: Any, root: str = "") -> str:
    """ "root.field.path: what is wrong" for the first problem of a pydantic ValidationError."""
    first = exc.errors()[0]
    where = ".".join(str(p) for p in (root, *first["loc"]) if p != "")
    return f"{where}: {first['msg']}"


class HeatskinError(Exception):
    """Base class: ``code`` is stable for clients, ``message`` is for people."""

    code = "heatskin_error"

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message

    def as_dict(self) -> dict[str, str]:
        """{"code", "message"}, as a failed job and an error answer carry it."""
        return {"code": self.code, "message": self.message}


class InvalidAsset(HeatskinError):
    """The uploaded files cannot be read or hold nothing we can skin."""

    code = "invalid_asset"


class UnsupportedFormat(HeatskinError):
    """A file type we do not read, or an output format that cannot hold this asset."""

    code = "unsupported_format"


class LimitExceeded(HeatskinError):
    """The asset is larger than the configured caps (vertices, joints, resolution...)."""

    code = "limit_exceeded"
