"""`onepose report`: print the table of a results file (JSON or CSV written by `eval.report`).

    onepose report results.json|results.csv [--cm-degree K ...] [--add-fraction F] [--proj2d-px P]

Re-aggregates the frames with other success thresholds when asked (defaults: the reference's, SPEC 4).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from onepose_jax.cli._args import UsageError, parse
from tyro.conf import Positional

COMMAND = "report"
HELP = "print the per-object and mean-over-objects table of a results.json / results.csv"


@dataclass(frozen=True)
class ReportArgs:
    """Print the per-object and mean-over-objects table of a results file (`eval.report.write_report`)."""

    results: Positional[Path]
    """results.json or results.csv written by eval.report.write_report"""
    cm_degree: tuple[float, ...] = (1.0, 3.0, 5.0)
    """k of the "k cm-k deg" success rates (default: the reference's 1 3 5)"""
    add_fraction: float = 0.1
    """ADD(-S) success below this fraction of the object diameter"""
    proj2d_px: float = 5.0
    """Proj2D success below this mean reprojection distance (pixels, full image)"""


def parse_args(argv: list[str]) -> ReportArgs:
    return parse(ReportArgs, argv, prog="onepose report")


def run(argv: list[str]) -> int:
    args = parse_args(argv)
    if not args.cm_degree:
        raise UsageError("--cm-degree needs at least one value")
    from onepose_jax.eval import metrics as M
    from onepose_jax.eval.report import format_table, read_csv, read_json, summarize

    if args.results.is_dir():
        raise IsADirectoryError(f"{args.results}: a folder; give its results.json or results.csv")
    frames = read_csv(args.results) if args.results.suffix.lower() == ".csv" else read_json(args.results)
    th = M.Thresholds(cm_degree=args.cm_degree, add_fraction=args.add_fraction, proj2d_px=args.proj2d_px)
    print(format_table(summarize(frames, th)))
    return 0
