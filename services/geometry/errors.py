"""Errors raised by the pure geometry functions."""


class GeometryError(ValueError):
    """Invalid geometric input; ``field`` names the offending input for API error lists."""

    def __init__(self, message: str, field: str | None = None):
        super().__init__(message)
        self.message = message
        self.field = field
