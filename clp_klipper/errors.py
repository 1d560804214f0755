"""Errors a user can act on. The CLI prints them as one line and exits non-zero."""


class ClpError(Exception):
    """Base class: the message says what went wrong and what to do."""


class GcodeError(ClpError):
    """Malformed or unusable G-code. `line` is 1-based when known."""

    def __init__(self, message: str, line: int | None = None, path: str | None = None):
        self.line = line
        self.path = path
        where = ""
        if path:
            where = f"{path}:"
        if line is not None:
            where += f"{line}: " if path else f"line {line}: "
        elif where:
            where += " "
        super().__init__(where + message)


class CalibrationError(ClpError):
    """A calibration file that is missing, malformed or physically implausible."""


class CameraError(ClpError):
    """A camera that returned nothing, a bad frame, or timed out."""


class PrinterError(ClpError):
    """The printer refused, disconnected or reported an error."""
