"""`onepose reconstruct`: the keypoint-free SfM of a reference capture into an object model (docs/sfm.md).

    onepose reconstruct CAPTURE_OBJECT_DIR --out MODEL_DIR [--sequences 0 ...] [--weights W] [--down-ratio 5]
                        [--side S] [--matcher-weights M]

The model is built at the side its 2D-3D matcher was trained at (the shipped matcher_tiny's 256, or that of
`--matcher-weights`), whatever the capture's crop size; the model records it and `onepose estimate` matches
its queries at that side.

Writes MODEL_DIR/object_model/ (points, features, tracks, provenance), model_refined.ply, model_coarse.ply, the
COLMAP work folder and report.json; a killed run resumes from its last finished stage (`--force` redoes all).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

from onepose_jax.cli._args import check_out, check_weights, parse
from onepose_jax.sfm.config import ReconstructConfig
from tyro.conf import OmitArgPrefixes, Positional

COMMAND = "reconstruct"
HELP = "keypoint-free SfM: a reference capture (OnePose layout) -> an object model and its point clouds"


@dataclass(frozen=True)
class ReconstructArgs:
    """Reconstruct an object from its reference sequence(s) with known poses (SPEC 2): LoFTR coarse matches,
    COLMAP triangulation with the poses fixed, fine-matching track refinement and a depth-only LM solve. The
    SfM's own flags are the fields of `sfm.ReconstructConfig`."""

    capture: Positional[Path]
    """object folder in the OnePose layout (color/, intrin_ba/, poses_ba/ per sequence, box3d_corners.txt)"""
    out: Path = Path("out/model")
    """model folder to write"""
    weights: Path | None = None
    """LoFTR checkpoint folder (`onepose convert`, `onepose train export`; None: the shipped loftr_sfm_tiny)"""
    matcher_weights: Path | None = None
    """the 2D-3D matcher checkpoint the model is built for (its trained side is the default --side; None: the
    shipped matcher_tiny)"""
    sfm: Annotated[ReconstructConfig, OmitArgPrefixes] = ReconstructConfig()
    """the SfM's settings"""
    force: bool = False
    """redo every stage even when its output is there"""
    no_progress: bool = False
    """no progress bars"""


def parse_args(argv: list[str]) -> ReconstructArgs:
    return parse(ReconstructArgs, argv, prog="onepose reconstruct")


def run(argv: list[str]) -> int:
    args = parse_args(argv)
    if not (args.capture / "box3d_corners.txt").is_file():
        raise FileNotFoundError(f"{args.capture}: not an object folder of the OnePose layout (no box3d_corners.txt)")
    check_out(args.out)
    check_weights(args.weights)
    check_weights(args.matcher_weights)
    from onepose_jax.nets.checkpoint import checkpoint_sha256
    from onepose_jax.nets.pretrained import build_side, load_network, weights_path
    from onepose_jax.sfm.reconstruct import read_capture, reconstruct

    config = dataclasses.replace(args.sfm, side=build_side(args.sfm.side, args.matcher_weights))
    read_capture(args.capture, config)  # the capture is checked before a network loads
    model, _ = load_network("loftr", args.weights)
    folder = args.weights if args.weights is not None else weights_path("loftr_sfm_tiny")
    weights_id = f"{folder.name}@sha256:{checkpoint_sha256(folder)}"
    obj, report = reconstruct(args.capture, args.out, model, config, weights_id=weights_id, force=args.force,
                              progress=not args.no_progress)
    st = report["stages"]
    print(f"{args.capture.name}: {report['frames']} frames, {st['pairs']['count']} pairs, "
          f"{st['coarse']['matches']} coarse matches, {st['triangulate']['points']} triangulated -> "
          f"{obj.num_points} points at {obj.side} px in {report['seconds']:.1f} s")
    print(f"wrote {args.out / 'object_model'}, {args.out / 'model_refined.ply'}, {args.out / 'model_coarse.ply'}, "
          f"{args.out / 'report.json'}")
    return 0
