"""The ``helijax`` command line: parses arguments and calls library functions.

Each subcommand lives in :mod:`helijax.commands` as a module with
``register(subparsers)``; the work itself stays in the library.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import warnings

from helijax.errors import HelijaxError
from helijax.version import __version__

_PACKAGE_DIR = os.path.dirname(os.path.abspath(__file__))
# Subcommand modules, in the order ``helijax --help`` lists them.
COMMANDS = ("simulate", "import_stanford", "import_log", "fit", "evaluate", "rollout", "export", "mpc", "reproduce")


class _OneLineParser(argparse.ArgumentParser):
    """argparse, but a bad argument is one line (like every other helijax error), not the usage block too."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _OneLineParser(
        prog="helijax",
        description="Learn aerobatic helicopter dynamics from flight logs (Punjani & Abbeel, ICRA 2015).",
    )
    parser.add_argument("--version", action="version", version=f"helijax {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"helijax.commands.{name}").register(sub)
    return parser


def _one_line_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """helijax's own warnings as ``helijax: warning: ...``; other libraries' keep Python's format."""
    if filename.startswith(_PACKAGE_DIR):
        print(f"helijax: warning: {message}", file=sys.stderr if file is None else file)
    else:
        print(warnings.formatwarning(message, category, filename, lineno, line), end="",
              file=sys.stderr if file is None else file)


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "run", None):
        parser.print_help()
        return 0
    try:
        with warnings.catch_warnings():  # restores the global hook after an in-process call
            warnings.showwarning = _one_line_warning
            return int(args.run(args) or 0)
    except HelijaxError as e:
        print(f"helijax {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"helijax {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
