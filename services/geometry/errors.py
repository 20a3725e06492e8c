"""The one exception type of the geometry package."""

from __future__ import annotations


class GeometryError(ValueError):
    """Input the geometry cannot work with; `field` names the offending input.

    `field` is e.g. "keypoints" or "f_min" (None when no single input is to blame).

    A subclass of ValueError so that callers that only know the standard library still catch it;
    the web layer maps it to a 422 problem with `field` as the pointer.
    """

    message: str
    field: str | None

    def __init__(self, message: str, field: str | None = None):
        super().__init__(message)
        self.message = message
        self.field = field
