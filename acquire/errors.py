"""The one exception type that reaches the user as a one-line message (exit code 2)."""


class UserError(Exception):
    """Bad input or environment that the user can fix: printed as one line, never a traceback."""
