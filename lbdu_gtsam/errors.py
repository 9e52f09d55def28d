"""The one error type for bad input, so the CLI can print it without a traceback."""

from __future__ import annotations

from pathlib import Path


class DataError(ValueError):
    """Input that cannot be used as it is.

    The message always names where (file, and line or field when known) and what
    was expected, e.g. ``imu0/data.csv, line 12: expected 7 columns, got 6``.
    """

    def __init__(self, where: str | Path, what: str, *, line: int | None = None,
                 field: str | None = None) -> None:
        loc = str(where)
        if line is not None:
            loc += f", line {line}"
        if field is not None:
            loc += f", field '{field}'"
        super().__init__(f"{loc}: {what}")
        self.where = str(where)
        self.line = line
        self.field = field
