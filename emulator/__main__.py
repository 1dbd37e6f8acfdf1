"""Command line: ``python -m emulator <command> --help``."""

from __future__ import annotations

import argparse
import importlib
import sys

# command -> module; each module defines HELP (one line), add_arguments(parser) and run(args) -> int.
COMMANDS: dict[str, str] = {
    "generate": "emulator.cli.generate",
    "loop": "emulator.cli.loop",
    "compare": "emulator.cli.compare",
    "loadtest": "emulator.cli.loadtest",
}


def build_parser() -> argparse.ArgumentParser:
    """The parser with one subcommand per entry of ``COMMANDS``."""
    parser = argparse.ArgumentParser(prog="python -m emulator", description=(
        'Emulate the house, generate identification data, close the loop.'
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

    Bad input that a command raises as a ``ValueError`` (every error class of the package is one) or an
    ``OSError`` (a missing or unreadable file) ends in one line on stderr and exit code 2, not a traceback; a
    Ctrl-C that the command does not handle itself in one line and 130.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args._run(args))
    except (ValueError, OSError) as error:
        print(f"{parser.prog} {args.command}: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # Ctrl-C before a command's own handling (set-up, warm-up): nothing to report
        print(f"{parser.prog} {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
