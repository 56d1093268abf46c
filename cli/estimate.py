"""`onepose estimate`: 6-DoF object poses of query sequences from an object model (SPEC 4, docs/pose.md).

    onepose estimate MODEL SEQUENCE ... --out DIR [--weights W] [--side S] [--pnp-threshold 3.3] [--no-refine]
                     [--baseline sift] [--crop gt-box|detect] [--capture CAPTURE] [--batch 4] [--no-pictures]

The query crops are matched at the side the object model was built at (it records it); `--side` (old name
`--size`) may only repeat that side.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

from onepose_jax.cli._args import UsageError, check_out, check_weights, parse
from onepose_jax.pose.estimate import EstimateConfig
from onepose_jax.pose.lifted import LiftConfig
from onepose_jax.pose.matchers import MatchSelection
from tyro.conf import OmitArgPrefixes, Positional

COMMAND = "estimate"
HELP = "6-DoF poses of query sequences against an object model (matcher or SIFT), PnP-RANSAC, refinement"


@dataclass(frozen=True)
class EstimateArgs:
    """Estimate the object's pose in every frame of query sequences (OnePose layout: the `color/` crops of the
    projected box and `intrin_ba/`, the reference's evaluation protocol); where a sequence has true poses, the
    poses are also scored (cm-degree, ADD, Proj2D)."""

    model: Positional[Path]
    """object model folder (`onepose reconstruct`'s <out>/object_model, or <out> itself)"""
    sequences: Positional[tuple[Path, ...]]
    """query sequence folders"""
    out: Path = Path("out/estimate")
    """output folder: <sequence>/estimates.json and poses/<frame>.txt; results.json/csv and summary.txt"""
    weights: Path | None = None
    """matcher checkpoint folder (None: the shipped matcher_tiny)"""
    baseline: Literal["none", "sift"] = "none"
    """sift: also estimate with the SIFT 2D-3D baseline (a SIFT SfM of the model's own reference images)"""
    thr: float | None = None
    """coarse match threshold (None: the checkpoint's)"""
    pnp: Literal["reference", "colmap", "magsac"] = "colmap"
    """the PnP solver (`ops.pnp`): colmap = COLMAP's P3P LO-RANSAC with refinement (the default, chosen on
    validation), reference = the reference's EPnP-RANSAC, magsac = OpenCV's USAC MAGSAC++ with an SQPnP refit"""
    pnp_threshold: float = 5.0
    """PnP-RANSAC reprojection threshold in pixels of the query crop (chosen on validation; the reference's EPnP:
    3.3 / 8 / 5)"""
    loftr_weights: Path | None = None
    """LoFTR checkpoint of the detector (--crop detect; None: the shipped loftr_sfm_tiny)"""
    capture: Path | None = None
    """the capture folder the model was built from, for --crop detect and --baseline sift (None: the one its
    provenance records; either way it must hold the model's reference images unchanged)"""
    estimate: Annotated[EstimateConfig, OmitArgPrefixes] = EstimateConfig()
    """the estimation settings"""
    select: Annotated[MatchSelection, OmitArgPrefixes] = MatchSelection()
    """which of the matcher's matches go on to PnP"""
    lift: LiftConfig = LiftConfig()
    """LoFTR's lifted matches (--matches loftr|both; LoFTR: --loftr-weights)"""
    no_pictures: bool = False
    """skip the box pictures and the success-rate curves"""


def parse_args(argv: list[str]) -> EstimateArgs:
    return parse(EstimateArgs, argv, prog="onepose estimate")


def run(argv: list[str]) -> int:
    args = parse_args(argv)
    if not args.sequences:
        raise UsageError("name at least one query sequence folder")
    est = args.estimate
    check_out(args.out)
    if not args.pnp_threshold > 0:  # nan too
        raise UsageError(f"--pnp-threshold must be > 0, got {args.pnp_threshold}")
    if args.thr is not None and not 0 <= args.thr <= 1:
        raise UsageError(f"--thr must be in [0, 1], got {args.thr}")
    check_weights(args.weights)
    model_dir = args.model / "object_model" if (args.model / "object_model").is_dir() else args.model
    check_weights(args.loftr_weights)
    for s in args.sequences:
        if est.crop == "gt-box" and not (s / "color").is_dir():
            raise FileNotFoundError(f"{s}: not a sequence folder of the OnePose layout (no color/)")
        if est.crop == "detect" and not (s / "color_full").is_dir():
            raise FileNotFoundError(f"{s}: --crop detect needs the full frames (no color_full/)")
    from onepose_jax.eval.pose_eval import estimate_methods, sequence_keys
    from onepose_jax.eval.report import format_table
    from onepose_jax.nets.pretrained import load_network
    from onepose_jax.ops.pnp import PnPConfig
    from onepose_jax.pose.matchers import matcher_2d3d, resolve_side
    from onepose_jax.sfm.object_model import ObjectModel

    sequence_keys(args.sequences)  # two sequences of one key would overwrite each other: refused up front
    model = ObjectModel.load(model_dir)
    try:
        resolve_side(model.side, est.side, "--side")
    except ValueError as err:
        raise UsageError(str(err)) from None
    config = dataclasses.replace(est, pnp=PnPConfig(method=args.pnp, threshold_px=args.pnp_threshold))
    net, _ = load_network("matcher", args.weights)
    methods = {"ours": matcher_2d3d(net, model, args.thr, max_batch=est.batch, select=args.select)}
    if args.baseline == "sift":
        from onepose_jax.eval.sift import sift_baseline

        methods["sift"] = sift_baseline(model, args.out / "sift_sfm", args.capture)
    detector, lifters = None, {}
    if est.crop == "detect" or est.matches != "matcher":
        loftr, _ = load_network("loftr", args.loftr_weights)
    if est.crop == "detect":
        from onepose_jax.pose.detect import DetectConfig, Detector, reference_views

        detector = Detector(loftr, reference_views(model, DetectConfig().references, args.capture))
    if est.matches != "matcher":
        from onepose_jax.pose.lifted import LoftrLifter

        lifters["ours"] = LoftrLifter(loftr, model, args.lift, args.capture)
    summaries = estimate_methods(methods, list(args.sequences), args.out, config, pictures=not args.no_pictures,
                                 detector=detector, lifters=lifters)
    for method, (summary, _) in summaries.items():
        print(f"{method}:\n{format_table(summary)}")
    print(f"wrote {args.out}")
    return 0
