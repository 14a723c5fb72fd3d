"""The project's own exceptions.

`capture/` and `solver/` raise these; operators catch `MocapError` and report it with
`self.report({'ERROR'}, str(err))`, the CLI prints it and exits non-zero.  Messages name
the file or frame concerned.
"""


class MocapError(Exception):
    """Base class of every error Metaball Mocap reports to a user."""


class InputError(MocapError):
    """Bad input: a missing, unreadable or inconsistent file, folder or argument."""

    def __init__(self, message, path=None, frame=None):
        super().__init__(message)
        self.path = path
        self.frame = frame


class CalibrationError(InputError):
    """A calibration file that cannot be used (wrong shapes, not a rotation, ...)."""


class SolverError(MocapError):
    """The solver was asked something it cannot do (inconsistent body model, ...)."""


class Cancelled(MocapError):
    """The user cancelled a long run; results computed so far are kept."""
