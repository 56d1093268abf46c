"""The `onepose` command.

Each subcommand is a module in this package that defines ``COMMAND`` (its name), ``HELP`` (one line) and
``run(argv: list[str]) -> int``. Modules are found by name, so adding a subcommand touches only its own file;
heavy imports (jax, torch, the renderer) belong inside ``run`` to keep ``onepose --help`` fast.
"""

from __future__ import annotations

import importlib
import pkgutil
import sys

import onepose_jax.cli as _pkg


def _commands() -> dict[str, object]:
    found = {}
    for info in pkgutil.iter_modules(_pkg.__path__):
        if info.name.startswith("_") or info.name == "main":
            continue
        mod = importlib.import_module(f"{_pkg.__name__}.{info.name}")
        if hasattr(mod, "COMMAND") and hasattr(mod, "run"):
            found[mod.COMMAND] = mod
    return dict(sorted(found.items()))


def _usage(commands: dict[str, object]) -> str:
    lines = ["usage: onepose <command> [options]", "", "OnePose++ in JAX: SfM, 2D-3D matching, training, evaluation.", "",
             "commands:"]
    width = max((len(name) for name in commands), default=8)
    lines += [f"  {name:<{width}}  {mod.HELP}" for name, mod in commands.items()]
    lines += ["", "Run `onepose <command> --help` for the options of one command."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    commands = _commands()
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage(commands))
        return 0
    name, rest = argv[0], argv[1:]
    if name not in commands:
        print(f"onepose: unknown command {name!r}\n\n{_usage(commands)}", file=sys.stderr)
        return 2
    return int(commands[name].run(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
