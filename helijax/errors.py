"""The project's user-facing errors: the CLI prints their message on one line and exits 2."""

import os
import stat


class HelijaxError(Exception):
    """Bad input a user can fix (a file, a line, a value); never a bug in helijax."""


def not_a_file(path, missing: str = "missing file") -> str:
    """Why ``path`` is not a readable regular file ('' when it is): missing, or a directory, FIFO or device.

    Checked before opening, so a FIFO never blocks the reader and a device is never read.
    """
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        return missing
    except OSError as e:
        return f"unreadable ({e.strerror})"
    if stat.S_ISREG(mode):
        return ""
    kind = ("a directory" if stat.S_ISDIR(mode) else "a FIFO" if stat.S_ISFIFO(mode) else
            "a device" if stat.S_ISCHR(mode) or stat.S_ISBLK(mode) else "a socket" if stat.S_ISSOCK(mode) else
            "not a plain file")
    return f"not a regular file ({kind})"


def read_plain_file(path, error=HelijaxError) -> bytes:
    """The bytes of ``path``, or ``error("path: why")`` where it is no readable regular file (:func:`not_a_file`)."""
    problem = not_a_file(path)
    if problem:
        raise error(f"{path}: {problem}")
    with open(path, "rb") as fh:
        return fh.read()
