"""The project's user-facing errors: the CLI prints their message on one line and exits 2."""


class HelijaxError(Exception):
    """Bad input a user can fix (a file, a line, a value); never a bug in helijax."""
