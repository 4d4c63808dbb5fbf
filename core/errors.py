"""Project exceptions.

A `CaptureError` is a user mistake (a bad capture, a wrong option): the command line
prints its message and exits with code 2, without a traceback. Every message names
the file concerned and says what to do.
"""


class CaptureError(Exception):
    """The user's input is wrong; the message names the file and the fix."""


class StageError(Exception):
    """A stage could not produce a trustworthy result from valid input
    (e.g. a registration that does not fit). Also exit code 2: the data, not the code,
    is at fault, and the message carries the numbers."""
