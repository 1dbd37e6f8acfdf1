"""A small Dockerfile reader for the deployment tests: stages, their instructions, and the default target.

Handles what our Dockerfile uses: comments, ``\\`` line continuations, ``FROM image AS name``, JSON (exec form)
and shell arguments. Not a general parser: hadolint is the linter, this only lets tests read values.
"""

from __future__ import annotations

import json
import shlex
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["Instruction", "Stage", "exec_form", "read_stages"]


@dataclass(frozen=True)
class Instruction:
    """One instruction of a stage."""

    keyword: str
    """Upper-case instruction, e.g. ``COPY``."""
    args: str
    """Everything after the keyword, continuations joined with single spaces."""
    line: int
    """1-based line where it starts."""


@dataclass(frozen=True)
class Stage:
    """One ``FROM`` and the instructions up to the next one."""

    name: str
    """The ``AS`` name (or the stage's index as text when unnamed)."""
    base: str
    """The image or stage it starts from, as written."""
    instructions: tuple[Instruction, ...] = field(default=())
    """Its instructions in order, without the ``FROM``."""

    def find(self, keyword: str) -> list[Instruction]:
        """The instructions with this keyword, in order."""
        return [ins for ins in self.instructions if ins.keyword == keyword.upper()]


def _logical_lines(text: str) -> list[tuple[int, str]]:
    """(line number, text) of each instruction, comments dropped and continuations joined."""
    out: list[tuple[int, str]] = []
    pending: list[str] = []
    start = 0
    for number, raw in enumerate(text.splitlines(), start=1):
        stripped = raw.strip()
        if not pending and (not stripped or stripped.startswith("#")):
            continue
        if pending and stripped.startswith("#"):
            continue
        if not pending:
            start = number
        if stripped.endswith("\\"):
            pending.append(stripped[:-1].strip())
            continue
        pending.append(stripped)
        out.append((start, " ".join(part for part in pending if part)))
        pending = []
    if pending:
        raise ValueError(f"Dockerfile line {start}: continuation '\\' at the end of the file")
    return out


def read_stages(path: Path) -> tuple[dict[str, str], list[Stage]]:
    """The global ``ARG`` defaults (before the first ``FROM``) and the stages in order; the last is the default."""
    global_args: dict[str, str] = {}
    stages: list[Stage] = []
    current: list[Instruction] | None = None
    name = base = ""
    for number, text in _logical_lines(path.read_text(encoding="utf-8")):
        keyword, _, args = text.partition(" ")
        keyword = keyword.upper()
        if keyword == "FROM":
            if current is not None:
                stages.append(Stage(name, base, tuple(current)))
            words = shlex.split(args)
            words = [word for word in words if not word.startswith("--")]
            base = words[0]
            name = words[2] if len(words) >= 3 and words[1].upper() == "AS" else str(len(stages))
            current = []
        elif current is None:
            if keyword != "ARG":
                raise ValueError(f"Dockerfile line {number}: only ARG may come before the first FROM, got {keyword}")
            key, _, value = args.partition("=")
            global_args[key.strip()] = value.strip()
        else:
            current.append(Instruction(keyword, args.strip(), number))
    if current is not None:
        stages.append(Stage(name, base, tuple(current)))
    return global_args, stages


def exec_form(instruction: Instruction) -> list[str]:
    """The JSON list of an exec-form instruction (``CMD [...]``, ``HEALTHCHECK ... CMD [...]``)."""
    args = instruction.args
    start = args.find("[")
    if start < 0:
        raise ValueError(f"Dockerfile line {instruction.line}: {instruction.keyword} is not in exec (JSON) form")
    value = json.loads(args[start:])
    if not (isinstance(value, list) and all(isinstance(item, str) for item in value)):
        raise ValueError(f"Dockerfile line {instruction.line}: expected a JSON list of strings, got {value!r}")
    return value
