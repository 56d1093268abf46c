"""What every `onepose` command shares: the tyro parse call and the error for a bad command line.

Each command's options are one frozen dataclass (its fields are the flags: `snake_case` -> `--kebab-case`,
`bool` fields are plain flags, `tuple[X, ...]` fields take one or more values, `Positional[...]` fields are
positional). `parse` turns argv into that dataclass with the same tyro settings for every command.
"""

from __future__ import annotations

import contextlib
import io
import re
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")


class UsageError(ValueError):
    """A command line that parses but makes no sense (a value out of range, an unknown name, a missing
    option that another one needs): `onepose` prints it as one line and exits with status 2."""


def parse(cls: type[T], argv: Sequence[str], prog: str, default: Any = None) -> T:
    """Parse `argv` into the dataclass `cls` (help text: the class and field docstrings).

    tyro settings of every command: no `--flag / --no-flag` pairs (a `bool` field defaulting to False is
    `--flag`, one defaulting to True is `--no-flag`). `--help` and parse errors exit through SystemExit (0 / 2)
    after tyro has printed the help or the error.
    """
    import tyro

    kwargs = {} if default is None else {"default": default}
    told = io.StringIO()
    try:
        with contextlib.redirect_stderr(told):
            return tyro.cli(cls, args=list(argv), prog=prog, config=(tyro.conf.FlagCreatePairsOff,), **kwargs)
    except SystemExit as stop:
        if stop.code in (None, 0):
            sys.stderr.write(told.getvalue())
            raise
        line = one_line(told.getvalue(), prog) or f"bad command line (see {prog} --help)"
        refused = re.match(r"Value error\W+Error parsing [a-z][\w.]*: (.+?)(?: -{3,}.*| \(see .*|;.*)?$", line)
        if refused:  # a config whose fields are flags refused a value: its message, with the flag's name
            line = f"{flag_message(refused.group(1))} (see {prog} --help)"
        raise UsageError(line) from None


def flag_message(message: str) -> str:
    """A config's check message ("down_ratio must be >= 1", "ReconstructConfig.side must be ...") with the field
    named as its flag ("--down-ratio must be >= 1"), for the configs whose fields are a command's flags."""
    match = re.match(r"(?:[A-Z]\w*\.)?([a-z][a-z0-9_]*) (must|is)\b", message)
    if match is None:
        return message
    return f"--{match.group(1).replace('_', '-')}" + message[match.end(1):]


_BOX = "│╭╮╰╯─┃━┏┓┗┛ \t"


def one_line(panel: str, prog: str) -> str:
    """tyro's error panel (a box of sections) as one line: sections joined by '; ', the help hint last."""
    sections: list[list[str]] = [[]]
    for raw in panel.splitlines():
        text = raw.strip(_BOX)
        if not text:
            if raw.strip():
                sections.append([])  # a rule inside the box separates sections
            continue
        if text.startswith("For full helptext"):
            break
        sections[-1].append(" ".join(text.split()))
    body = "; ".join(" ".join(sec) for sec in sections if sec)
    return f"{body} (see {prog} --help)" if body else ""


def check_side(side: int | None, flag: str = "--side", minimum: int | None = None) -> None:
    """A crop side the networks take (`ops.side.check_side`, at least `minimum` where given; None passes: the
    command's default), as a usage error naming the flag."""
    from onepose_jax.ops.side import MIN_SIDE
    from onepose_jax.ops.side import check_side as rule

    if side is not None:
        try:
            rule(side, flag, MIN_SIDE if minimum is None else minimum)
        except ValueError as err:
            raise UsageError(str(err)) from None


def check_weights(path: Path | None) -> None:
    """Fail fast (before rendering or importing JAX) when a `--weights` folder does not exist."""
    if path is not None and not path.is_dir():
        kind = "not a folder" if path.exists() else "no such checkpoint folder"
        raise FileNotFoundError(f"{path}: {kind} (give a folder written by `onepose convert` or `onepose train "
                                "export`, or leave --weights out for the shipped weights)")


def check_out(path: Path, flag: str = "--out") -> None:
    """Fail before any work where an output folder is an existing file (the results would be lost at the end)."""
    if path.exists() and not path.is_dir():
        raise UsageError(f"{flag} {path} is a file, not a folder")
