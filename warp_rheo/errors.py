"""The one base class of user-facing errors: the CLI prints the message as one line and exits with code 2."""


class UserError(ValueError):
    """Bad input named in one line (a scene key, a file, a folder, a time step)."""


class OutputError(UserError):
    """An output path that cannot be written; the message names it."""
