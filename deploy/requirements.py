"""Print the requirements of chosen extras of ``pyproject.toml``, one per line, for ``pip install -r``.

The Dockerfile runs it in a stage of its own, so that the dependency layers of an image are rebuilt only when the
extras it installs change, not on every edit of ``pyproject.toml``. Standard library only (Python >= 3.11).

    python3 deploy/requirements.py pyproject.toml service > requirements-service.txt
"""

from __future__ import annotations

import argparse
import sys
import tomllib
from pathlib import Path

__all__ = ["ExtraError", "requirements"]


class ExtraError(ValueError):
    """A requested extra is not in ``[project.optional-dependencies]``; the message lists the valid ones."""


def requirements(pyproject: Path, extras: list[str]) -> list[str]:
    """The base dependencies plus those of ``extras``, in file order, without duplicates.

    Raises :class:`ExtraError` naming an unknown extra and the valid ones.
    """
    project = tomllib.loads(pyproject.read_text(encoding="utf-8"))["project"]
    optional: dict[str, list[str]] = project.get("optional-dependencies", {})
    unknown = [extra for extra in extras if extra not in optional]
    if unknown:
        raise ExtraError(f"extras {unknown} are not defined in {pyproject}; expected some of {sorted(optional)}")
    lines = list(project.get("dependencies", []))
    for extra in extras:
        lines.extend(optional[extra])
    return list(dict.fromkeys(lines))


def main(argv: list[str] | None = None) -> int:
    """Command line: ``requirements.py PYPROJECT EXTRA [EXTRA ...]``; prints one requirement per line."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("pyproject", type=Path, help="path of pyproject.toml")
    parser.add_argument("extras", nargs="+", help="extras to include, e.g. service")
    args = parser.parse_args(argv)
    try:
        sys.stdout.write("".join(f"{line}\n" for line in requirements(args.pyproject, args.extras)))
    except ExtraError as error:
        parser.error(str(error))
    return 0


if __name__ == "__main__":
    sys.exit(main())
