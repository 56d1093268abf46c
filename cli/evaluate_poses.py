"""`onepose evaluate-poses`: held-out pose estimation over several objects, ours beside SIFT (docs/pose.md).

    onepose evaluate-poses [CAPTURE ...] --out DIR [--weights W] [--loftr-weights L] [--size 256]
                           [--crop gt-box|detect] [--no-sift] [--force]

Each object folder's reference (first) sequence is reconstructed with our SfM, its test (last) sequence is
estimated against that model with the 2D-3D matcher and with the SIFT baseline, and the frames of all objects
are scored together (per object, the reference's mean over objects, pooled): `eval.pose_eval`, the pipeline
`onepose demo` runs on one object. Without captures, the bundled validation objects are rendered first into
`<out>/captures` (or reused when already there).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

from onepose_jax.cli._args import UsageError, check_out, check_weights, parse
from onepose_jax.pose.estimate import EstimateConfig
from onepose_jax.pose.lifted import LiftConfig
from onepose_jax.pose.matchers import MatchSelection
from tyro.conf import OmitArgPrefixes, Positional

COMMAND = "evaluate-poses"
HELP = "held-out 6-DoF pose figures over several objects (reconstruct + estimate), ours beside SIFT"


@dataclass(frozen=True)
class EvaluatePosesArgs:
    """Reconstruct each object from its reference sequence, estimate its test sequence with the 2D-3D matcher
    and with SIFT, score all frames together; write <out>/<method>/results.json|csv, summary.txt,
    <out>/cm_degree_curve.png, <out>/report.json and the box pictures under <out>/estimate/."""

    captures: Positional[tuple[Path, ...]] = ()
    """object folders of the OnePose layout with a reference and a test sequence (none: the bundled validation
    objects, rendered into <out>/captures)"""
    out: Path = Path("out/evaluate_poses")
    """output folder"""
    weights: Path | None = None
    """2D-3D matcher checkpoint folder (None: the shipped matcher_tiny)"""
    loftr_weights: Path | None = None
    """LoFTR checkpoint of the SfM and the detector (None: the shipped loftr_sfm_tiny)"""
    estimate: Annotated[EstimateConfig, OmitArgPrefixes] = EstimateConfig()
    """the estimation settings (`onepose estimate`'s); here --side is also the side each object is reconstructed
    at (None: the side the 2D-3D matcher was trained at, 256 for the shipped one)"""
    thr: float | None = None
    """the matcher's coarse match threshold (None: the checkpoint's)"""
    pnp: Literal["reference", "colmap", "magsac"] = "colmap"
    """the PnP solver (`onepose estimate --pnp`)"""
    pnp_threshold: float = 5.0
    """PnP-RANSAC reprojection threshold in pixels of the query crop (chosen on validation)"""
    select: Annotated[MatchSelection, OmitArgPrefixes] = MatchSelection()
    """which of the matcher's matches go on to PnP"""
    lift: LiftConfig = LiftConfig()
    """LoFTR's lifted matches (--matches loftr|both)"""
    analyse: bool = False
    """also analyse every test frame (gt-box crops): the cause of each miss and the oracle figures (PnP on the
    correct matches only, without the refinement, on the coarse cells), into <out>/analysis.json and .md"""
    no_sift: bool = False
    """skip the SIFT baseline"""
    force: bool = False
    """redo the reconstructions even where a model is there"""


def parse_args(argv: list[str]) -> EvaluatePosesArgs:
    return parse(EvaluatePosesArgs, argv, prog="onepose evaluate-poses")


def run(argv: list[str]) -> int:
    args = parse_args(argv)
    check_out(args.out)
    if not args.pnp_threshold > 0:
        raise UsageError(f"--pnp-threshold must be > 0, got {args.pnp_threshold}")
    if args.thr is not None and not 0 <= args.thr <= 1:
        raise UsageError(f"--thr must be in [0, 1], got {args.thr}")
    check_weights(args.weights)
    check_weights(args.loftr_weights)
    for c in args.captures:
        if not (c / "box3d_corners.txt").is_file():
            raise FileNotFoundError(f"{c}: not an object folder of the OnePose layout (no box3d_corners.txt)")
    from onepose_jax.eval.match_eval import render_objects
    from onepose_jax.eval.pose_eval import run_pose_eval
    from onepose_jax.eval.report import format_table, methods_table
    from onepose_jax.nets.pretrained import build_side, load_network
    from onepose_jax.ops.files import atomic_write_text, encode_config
    from onepose_jax.ops.pnp import PnPConfig

    loftr, _ = load_network("loftr", args.loftr_weights)  # before rendering: a bad checkpoint fails fast
    net, _ = load_network("matcher", args.weights)
    side = build_side(args.estimate.side, args.weights)
    captures = list(args.captures)
    if not captures:
        from onepose_jax.data.synth import load_bundled

        bundled = load_bundled("default")
        captures = [d for d, _ in render_objects(bundled, bundled.split("val"), args.out / "captures")]
    config = dataclasses.replace(args.estimate, pnp=PnPConfig(method=args.pnp, threshold_px=args.pnp_threshold))
    result = run_pose_eval(captures, args.out, net, loftr, config=config, side=side, sift=not args.no_sift,
                           force=args.force, select=args.select, analyse=args.analyse, lift=args.lift,
                           thr=args.thr)
    report = {"captures": [str(c) for c in captures], "side": side, "estimate": encode_config(config),
              "thr": args.thr, "select": dataclasses.asdict(args.select), "lift": dataclasses.asdict(args.lift),
              "weights": str(args.weights or "matcher_tiny (shipped)"), "points": result.points,
              "seconds": result.seconds,
              "mean_over_objects": {m: s.mean_over_objects for m, s in result.summaries.items()},
              "per_object": {m: s.per_object for m, s in result.summaries.items()}}
    atomic_write_text(args.out / "report.json", json.dumps(report, indent=1) + "\n")
    for method, summary in result.summaries.items():
        print(f"\n{method}:\n{format_table(summary)}")
    print(f"\n{methods_table(result.summaries)}")
    if args.analyse:
        from onepose_jax.eval.pose_analysis import analysis_table

        print(f"\nanalysis (success rates in %, then frames per cause):\n{analysis_table(result.analysis)}")
    print(f"\nwrote {args.out / 'report.json'}, {args.out}/<method>/results.json and {args.out / 'cm_degree_curve.png'}")
    return 0
