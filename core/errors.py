"""Exceptions that carry a one-line, user-facing message naming the file and the problem."""


class InputError(ValueError):
    """Bad user input (file missing, malformed, inconsistent). ``str(e)`` is one line."""


class OutputExistsError(InputError):
    """Refusing to overwrite an existing output without ``force``/``overwrite``."""
