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

import jax

from helijax.errors import HelijaxError
from helijax.version import __version__

_PACKAGE_DIR = os.path.dirname(os.path.abspath(__file__))
# Subcommand modules, in the order ``helijax --help`` lists them.
COMMANDS = ("simulate", "import_stanford", "import_log", "fit", "evaluate", "rollout", "export", "mpc", "reproduce",
            "store")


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


def enable_compilation_cache() -> str | None:
    """Turn on JAX's persistent compilation cache for the command line; ``-> its directory`` (None: off).

    A second run of the same program then loads its compiled steps instead of
    compiling them again (a cached executable is the compiled one: results are
    unchanged). ``$XDG_CACHE_HOME/helijax/jax-compilation`` (``~/.cache/…``) unless
    JAX_COMPILATION_CACHE_DIR or an earlier setting names one;
    ``HELIJAX_COMPILATION_CACHE=0`` turns it off.
    """
    if os.environ.get("HELIJAX_COMPILATION_CACHE", "1") == "0":
        return None
    if jax.config.jax_compilation_cache_dir:
        return jax.config.jax_compilation_cache_dir
    root = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    path = os.path.join(root, "helijax", "jax-compilation")
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)  # the many small steps add up
    return path


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "run", None):
        parser.print_help()
        return 0
    enable_compilation_cache()
    try:
        with warnings.catch_warnings():  # restores the global hook after an in-process call
            warnings.showwarning = _one_line_warning
            return int(args.run(args) or 0)
    except HelijaxError as e:
        for line in str(e).splitlines() or [""]:  # a config error holds one line per setting out of its domain
            print(f"helijax {args.command}: error: {line}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"helijax {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
