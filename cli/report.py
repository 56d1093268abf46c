"""`onepose report`: print the table of a results file (JSON or CSV written by `eval.report`)."""

from __future__ import annotations

COMMAND = "report"
HELP = "print the per-object and mean-over-objects table of a results.json / results.csv"


def run(argv: list[str]) -> int:
    from onepose_jax.eval.report import main

    return main(argv, prog="onepose report")
