"""Command line: ``python -m training <command> --help``."""

from __future__ import annotations

import argparse
import importlib
import sys

# command -> module; each module defines HELP (one line), add_arguments(parser) and run(args) -> int.
COMMANDS: dict[str, str] = {
    "ingest": "training.cli_ingest",
    "sysid": "training.cli_sysid",
    "policy": "training.cli_policy",
}


def build_parser() -> argparse.ArgumentParser:
    """The parser with one subcommand per entry of ``COMMANDS``."""
    parser = argparse.ArgumentParser(prog="python -m training", description=(
        'Ingest a building\'s trend log, identify the building model and learn the DPC policy.'
    ))
    sub = parser.add_subparsers(dest="command", required=True, metavar="command")
    for name, module_name in COMMANDS.items():
        module = importlib.import_module(module_name)
        cmd = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(cmd)
        cmd.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv`` and run the chosen command; returns the process exit code.

    Bad input that a command raises as a ``ValueError`` (every error class of the package is one), an ``OSError``
    (a missing or unreadable file) or a ``FloatingPointError`` (training diverged: a loss not finite) ends in one
    line on stderr and exit code 2, not a traceback; nothing is written then.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args._run(args))
    except (ValueError, OSError, FloatingPointError) as error:
        print(f"{parser.prog} {args.command}: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
