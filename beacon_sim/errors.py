"""One error type for every bad input a user can hand us (files, fields, parameters)."""
from __future__ import annotations


class ConfigError(ValueError):
    """
    A malformed input file or parameter.

    ``str(err)`` is a single line naming the source (file or parameter) and the field, e.g.
    ``office.yaml: walls[3]: endpoint (31, 2) lies outside the extent 30 x 20``.
    """

    def __init__(self, source: str, field: str | None, message: str):
        self.source = str(source)
        self.field = field
        self.message = message
        where = f"{self.source}: {field}" if field else self.source
        super().__init__(f"{where}: {message}")
