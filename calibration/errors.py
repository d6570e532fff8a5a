"""Errors of the calibration package: one line that names the file and the line or field."""

from __future__ import annotations

from pathlib import Path


class CalibrationError(Exception):
    """Bad input (a samples CSV, a ``cal.toml``, a ``strip.toml``) or an impossible fit.

    ``str(err)`` is one line: ``FILE:LINE: message`` when a line is known, ``FILE: field
    'NAME': message`` when a field is known, else ``FILE: message``. The CLI prints it and
    exits with status 2.
    """

    def __init__(
        self,
        message: str,
        *,
        path: str | Path | None = None,
        line: int | None = None,
        field: str | None = None,
    ) -> None:
        self.message = message
        self.path = None if path is None else str(path)
        self.line = line
        self.field = field
        super().__init__(self._render())

    def _render(self) -> str:
        parts = []
        if self.path is not None:
            parts.append(self.path if self.line is None else f"{self.path}:{self.line}")
        elif self.line is not None:
            parts.append(f"line {self.line}")
        if self.field is not None:
            parts.append(f"field '{self.field}'")
        return ": ".join([*parts, self.message]).replace("\n", " ")
