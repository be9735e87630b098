"""The one exception type that reaches the user as a one-line message (exit code 2)."""


class UserError(Exception):
    """Bad input or environment that the user can fix: printed as one line, never a traceback."""


def read_input(path: str, limit: int | None = None, what: str = "a session log, .bin or vendor CSV file") -> bytes:
    """The bytes of an input file (the first ``limit`` bytes, or all of them); a missing,
    unreadable or directory path is a UserError naming it (``what``: what the path should be)."""
    try:
        with open(path, "rb") as f:
            return f.read() if limit is None else f.read(limit)
    except FileNotFoundError:
        raise UserError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise UserError(f"{path} is a directory; give {what}") from None
    except OSError as e:
        raise UserError(f"cannot read {path}: {e.strerror}") from None
