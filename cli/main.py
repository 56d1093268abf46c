"""The `onepose` command: finds the subcommands, runs one, and turns its errors into messages.

Each subcommand is a module in this package that defines ``COMMAND`` (its name), ``HELP`` (one line) and
``run(argv: list[str]) -> int``; its options are one frozen dataclass parsed by tyro (`cli/_args.py`).
Modules are found by name (COMMAND and HELP are read from their source: listing the commands imports none of
them), so adding a subcommand touches only its own file; heavy imports (jax, torch, the renderer) belong
inside ``run`` so that a command's ``--help`` is fast too.

Errors, for every command alike (`main`):

- a user error (`is_user_error`: bad input, not a bug) prints one line ``onepose <command>: error: <message>``
  on stderr and exits with status 2 for a bad command line (`UsageError`), 1 otherwise. tyro's own parse
  errors (unknown flag, a value of the wrong type) are printed by tyro and exit with status 2 as well;
- any other exception is a bug: its traceback is shown;
- ``--debug`` (anywhere on the command line, before or after the command name) or ``ONEPOSE_DEBUG=1`` shows
  the traceback of user errors too;
- Ctrl-C exits with status 130 (``onepose train`` first says which checkpoint the same command resumes from).
"""

from __future__ import annotations

import ast
import errno
import importlib
import importlib.util
import json
import os
import pkgutil
import sys
from pathlib import Path

import onepose_jax.cli as _pkg
from onepose_jax.cli._args import UsageError

#: Exceptions that mean bad input whoever raises them (besides the ValueErrors of `is_user_error`).
USER_ERRORS: tuple[type[BaseException], ...] = (
    UsageError,  # bad command line: exit status 2
    FileNotFoundError, NotADirectoryError, IsADirectoryError, PermissionError, FileExistsError,
    json.JSONDecodeError, UnicodeDecodeError,  # a file that is not what it should be
)
#: OSErrors that are the user's to fix: disk full, read-only file system.
USER_ERRNOS = (errno.ENOSPC, errno.EROFS)


def _raised_in_our_code(err: BaseException) -> bool:
    tb = err.__traceback__
    if tb is None:
        return False
    while tb.tb_next is not None:
        tb = tb.tb_next
    return str(tb.tb_frame.f_globals.get("__name__", "")).startswith("onepose_jax.")


def is_user_error(err: BaseException) -> bool:
    """Whether `err` means bad input (printed as one line) rather than a bug (traceback).

    User errors: `USER_ERRORS`; an OSError with errno ENOSPC or EROFS; every ValueError subclass this project
    defines (`UsageError`, `data.validate.CaptureError`, `nets.checkpoint.CheckpointError`,
    `nets.torch_reader.TorchCheckpointError`, `nets.convert.ConversionError`, `ops.files.ConfigError`, ...);
    and a plain ValueError raised by our own code (the innermost frame is in `onepose_jax`: the checks of
    configs and inputs). A ValueError from inside numpy, JAX or another library is a bug.
    """
    if isinstance(err, USER_ERRORS):
        return True
    if isinstance(err, OSError):
        return err.errno in USER_ERRNOS
    if isinstance(err, ValueError):
        return type(err).__module__.startswith("onepose_jax.") or _raised_in_our_code(err)
    return False


def error_message(err: BaseException) -> str:
    """The text after ``error:``: the file and the problem for OSErrors, the exception's message otherwise."""
    if isinstance(err, OSError) and err.filename is not None and err.strerror:
        where = f"{err.filename} -> {err.filename2}" if err.filename2 is not None else f"{err.filename}"
        return f"{where}: {err.strerror}"
    if isinstance(err, json.JSONDecodeError):
        return f"not valid JSON ({err})"
    return str(err) or type(err).__name__


def _declared(path: str) -> dict[str, object]:
    """The top-level string constants of a module's source and whether it defines run(), without importing it."""
    tree = ast.parse(Path(path).read_text(encoding="utf-8"))
    found: dict[str, object] = {}
    for node in tree.body:
        if isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name):
            if isinstance(node.value, ast.Constant) and isinstance(node.value.value, str):
                found[node.targets[0].id] = node.value.value
        elif isinstance(node, ast.FunctionDef) and node.name == "run":
            found["run"] = True
    return found


def _commands() -> dict[str, tuple[str, str]]:
    """{command: (module name, one-line help)} of the modules of this package that declare COMMAND, HELP and
    run; read from their source, so listing them imports none of them (`onepose --help` stays fast)."""
    found = {}
    for info in pkgutil.iter_modules(_pkg.__path__):
        if info.name.startswith("_") or info.name == "main":
            continue
        spec = importlib.util.find_spec(f"{_pkg.__name__}.{info.name}")
        declared = _declared(spec.origin) if spec is not None and spec.origin else {}
        if "COMMAND" in declared and "HELP" in declared and "run" in declared:
            found[declared["COMMAND"]] = (info.name, declared["HELP"])
    return dict(sorted(found.items()))


def _command(name: str):
    """The module of command `name` (imported now: only the command that runs pays for its imports)."""
    entry = _commands().get(name)
    return None if entry is None else importlib.import_module(f"{_pkg.__name__}.{entry[0]}")


def _usage(commands: dict[str, tuple[str, str]]) -> str:
    lines = ["usage: onepose [--debug] <command> [options]", "",
             "OnePose++ in JAX: SfM, 2D-3D matching, training, evaluation.", "", "commands:"]
    width = max((len(name) for name in commands), default=8)
    lines += [f"  {name:<{width}}  {help_line}" for name, (_, help_line) in commands.items()]
    lines += ["", "Run `onepose <command> --help` for the options of one command. --debug (or ONEPOSE_DEBUG=1)",
              "shows the traceback of an error."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run `onepose` with `argv` (default: sys.argv[1:]); returns the exit status (see the module docstring)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv or os.environ.get("ONEPOSE_DEBUG", "") not in ("", "0")
    argv = [a for a in argv if a != "--debug"]
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage(_commands()))
        return 0
    name, rest = argv[0], argv[1:]
    mod = _command(name)
    if mod is None:
        print(f"onepose: error: unknown command {name!r} (commands: {', '.join(_commands())}; "
              "see onepose --help)", file=sys.stderr)
        return 2
    try:
        return int(mod.run(rest) or 0)
    except SystemExit as stop:  # tyro: --help (0) or a parse error it has printed (2)
        if stop.code is None or isinstance(stop.code, int):
            return int(stop.code or 0)
        print(f"onepose {name}: error: {stop.code}", file=sys.stderr)
        return 1
    except BrokenPipeError:  # `onepose ... | head`: the reader left; say nothing more (Python's own recipe)
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    except KeyboardInterrupt as stop:
        if debug:
            raise
        print(f"onepose {name}: interrupted{f' ({stop})' if str(stop) else ''}", file=sys.stderr)
        return 130
    except Exception as err:
        if debug or not is_user_error(err):
            raise
        print(f"onepose {name}: error: {error_message(err)}", file=sys.stderr)
        return 2 if isinstance(err, UsageError) else 1


if __name__ == "__main__":
    sys.exit(main())
