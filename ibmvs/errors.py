"""Errors that the command line reports as one line (exit code 2) instead of a traceback."""


class IbmvsError(Exception):
    """Base class of every error caused by bad input or a bad setting.

    The message must be one line that names the file (or option) and the problem.
    """


class InputError(IbmvsError):
    """A file or folder given by the user is missing, unreadable, corrupted or inconsistent."""


class FormatError(InputError):
    """A file does not follow its format (truncated, corrupted, malformed)."""

    def __init__(self, path, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class UnsupportedCameraError(InputError):
    """A camera model that the pipeline cannot handle (fisheye, equirectangular, ...)."""
