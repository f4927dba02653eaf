"""The one error type users see: a bad value, named in one line."""


class VlarmorError(ValueError):
    """Bad input from the user: the CLI prints the message on one line and exits with status 2."""
