"""`onepose estimate`: 6-DoF object poses of query sequences from an object model (SPEC 4, docs/pose.md).

    onepose estimate MODEL SEQUENCE ... --out DIR [--weights W] [--size 256] [--pnp-threshold 3.3] [--no-refine]
                     [--baseline sift]
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from onepose_jax.cli._args import UsageError, check_weights, parse
from tyro.conf import Positional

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
    size: int = 256
    """side of the query crops (the side the model was reconstructed at)"""
    thr: float | None = None
    """coarse match threshold (None: the checkpoint's)"""
    pnp_threshold: float = 3.3
    """PnP-RANSAC reprojection threshold in pixels of the query crop (the reference's 3.3 / 8 / 5)"""
    no_refine: bool = False
    """keep PnP's pose (no refinement on its inliers)"""


def parse_args(argv: list[str]) -> EstimateArgs:
    return parse(EstimateArgs, argv, prog="onepose estimate")


def run(argv: list[str]) -> int:
    args = parse_args(argv)
    if not args.sequences:
        raise UsageError("name at least one query sequence folder")
    if args.size % 8 or args.size < 64:
        raise UsageError(f"--size must be a multiple of 8 and >= 64, got {args.size}")
    check_weights(args.weights)
    model_dir = args.model / "object_model" if (args.model / "object_model").is_dir() else args.model
    for s in args.sequences:
        if not (s / "color").is_dir():
            raise FileNotFoundError(f"{s}: not a sequence folder of the OnePose layout (no color/)")
    from onepose_jax.eval.estimate import EstimateConfig, estimate_sequence, frame_results, write_estimates
    from onepose_jax.eval.match_2d3d import matcher_2d3d
    from onepose_jax.eval.report import format_table, write_report
    from onepose_jax.ops.pnp import PnPConfig
    from onepose_jax.sfm.object_model import ObjectModel

    model = ObjectModel.load(model_dir)
    config = EstimateConfig(size=args.size, pnp=PnPConfig(threshold_px=args.pnp_threshold), refine=not args.no_refine)
    if args.weights is None:
        from onepose_jax.nets.pretrained import load_matcher

        net, _ = load_matcher()
    else:
        from onepose_jax.nets.checkpoint import load_model
        from onepose_jax.nets.matcher import OnePosePlusMatcher

        net, _ = load_model(args.weights)
        if not isinstance(net, OnePosePlusMatcher):
            raise ValueError(f"--weights {args.weights} holds a {type(net).__name__}, not a OnePose++ matcher")
    methods = {"ours": matcher_2d3d(net, model, args.thr)}
    if args.baseline == "sift":
        methods["sift"] = _sift_baseline(model, args.out / "sift_sfm", args.size)
    for method, match in methods.items():
        frames = []
        for s in args.sequences:
            records = estimate_sequence(match, s, config)
            out = args.out / method if len(methods) > 1 else args.out
            write_estimates(out, s.name, records)
            frames += frame_results(records, s)
        summary = write_report(args.out / method if len(methods) > 1 else args.out, frames)
        solved = sum(fr.T_est is not None for fr in frames)
        print(f"{method}: {solved} of {len(frames)} frames solved")
        print(format_table(summary))
    print(f"wrote {args.out}")
    return 0


def _sift_baseline(model, work: Path, size: int):
    """The SIFT 2D-3D matcher on a SIFT SfM of the reference images the model was built from."""
    from onepose_jax.eval.match_2d3d import sift_matcher_2d3d
    from onepose_jax.eval.sfm_eval import sift_sfm
    from onepose_jax.sfm.reconstruct import ReconstructConfig

    prov = model.provenance
    if prov.get("builder") != "sfm" or "capture" not in prov:
        raise ValueError("--baseline sift needs an object model written by `onepose reconstruct` (its provenance "
                         "names the capture and the reference images)")
    cfg = prov.get("config", {})
    sfm = sift_sfm(prov["capture"], work, ReconstructConfig(sequences=tuple(cfg.get("sequences", (0,))),
                                                           down_ratio=int(cfg.get("down_ratio", 1)), image_size=size))
    return sift_matcher_2d3d(sfm["points"], sfm["descriptors"])
