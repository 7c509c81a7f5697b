"""The ``separ`` command line: a thin shell over the library.

Every user-facing error (:class:`env.errors.InputError`, and argparse's own) is printed as one
line ``separ: error: ...`` on stderr with exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from env.errors import InputError
from separ_jax.commands import COMMANDS


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, status 2, as for every other bad input
        self.exit(2, f"separ: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    """The ``separ`` parser with one subcommand per module of :data:`separ_jax.commands.COMMANDS`."""
    parser = _Parser(prog="separ", description="SePar (Sequence Pathfinder) in pure JAX.")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in COMMANDS:
        importlib.import_module(f"separ_jax.commands.{name}").register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Runs ``separ`` on ``argv`` (default ``sys.argv[1:]``; no command = ``train``).

    Returns the exit status: 0, 2 for bad input (one ``separ: error:`` line), 130 on Ctrl-C.
    """
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if getattr(args, "run", None) is None:
            # The bare command runs the main job: the CPU training demo (`separ train`).
            args = parser.parse_args(["train"])
    except SystemExit as e:  # --help (0) or a usage error (2, already printed as one line)
        return int(e.code or 0)
    try:
        return int(args.run(args) or 0)
    except InputError as e:
        print(f"separ: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("separ: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
