"""Exceptions that carry a one-line, user-facing message naming the file and the problem."""


class InputError(ValueError):
    """Bad user input (file missing, malformed, inconsistent). ``str(e)`` is one line."""


class OutputExistsError(InputError):
    """Refusing to overwrite an existing output without ``force``/``overwrite``."""


class RunInterrupted(Exception):
    """A run stopped by Ctrl-C / SIGTERM / a cancel after keeping what it finished.

    ``partial``: the folder holding the finished part (None when nothing was kept);
    ``summary``: what the run did (for printing), or None; ``signum``: the signal, when known.
    """

    def __init__(self, message: str, partial=None, summary=None, signum: int | None = None):
        super().__init__(message)
        self.partial = partial
        self.summary = summary
        self.signum = signum
