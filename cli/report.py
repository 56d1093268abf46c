"""`onepose report`: print the table of a results file (JSON or CSV written by `eval.report`).

    onepose report results.json|results.csv [--cm-degree K ...] [--add-fraction F] [--proj2d-px P]

Re-aggregates the frames with other success thresholds when asked (defaults: the reference's, SPEC 4).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

from onepose_jax.cli._args import UsageError, parse
from onepose_jax.eval.metrics import Thresholds
from tyro.conf import OmitArgPrefixes, Positional

COMMAND = "report"
HELP = "print the per-object and mean-over-objects table of a results.json / results.csv"


@dataclass(frozen=True)
class ReportArgs:
    """Print the per-object and mean-over-objects table of a results file (`eval.report.write_report`)."""

    results: Positional[Path]
    """results.json or results.csv written by eval.report.write_report"""
    thresholds: Annotated[Thresholds, OmitArgPrefixes] = Thresholds()
    """the success thresholds (default: the reference's)"""


def parse_args(argv: list[str]) -> ReportArgs:
    return parse(ReportArgs, argv, prog="onepose report")


def run(argv: list[str]) -> int:
    args = parse_args(argv)
    if not args.thresholds.cm_degree:
        raise UsageError("--cm-degree needs at least one value")
    from onepose_jax.eval.report import format_table, read_csv, read_json, summarize

    if args.results.is_dir():
        raise IsADirectoryError(f"{args.results}: a folder; give its results.json or results.csv")
    frames = read_csv(args.results) if args.results.suffix.lower() == ".csv" else read_json(args.results)
    print(format_table(summarize(frames, args.thresholds)))
    return 0
