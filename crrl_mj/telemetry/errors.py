"""The exception and warning classes of the telemetry package."""

from __future__ import annotations

import os


class TelemetryFileError(Exception):
    """An MCAP file that cannot be read: missing, empty, not MCAP, or corrupt (CRC mismatch).

    The message is one line, ``"<path>: <problem>"``; ``path`` and ``problem`` are kept as
    attributes for callers that want them separately.
    """

    def __init__(self, path: str | os.PathLike[str], problem: str) -> None:
        self.path = os.fspath(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class TelemetryWarning(UserWarning):
    """Base class of the telemetry warnings."""


class TruncatedFileWarning(TelemetryWarning):
    """The file was cut short (its writer never finished); only complete chunks are read."""


class TelemetryWriteWarning(TelemetryWarning):
    """Writing failed (e.g. disk full); the writer stopped logging and the caller goes on."""


class NonFiniteValueWarning(TelemetryWarning):
    """A NaN/inf value was logged; it is stored as JSON null."""
