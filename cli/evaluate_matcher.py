"""`onepose evaluate-matcher`: 2D-3D match quality of a OnePose++ matcher on held-out rendered objects, beside the
SIFT 2D-3D baseline on the same frames (docs/training.md).

    onepose evaluate-matcher CAPTURE ... --models MODEL ... --out DIR [--weights W] [--side S] [--frames 16]
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

from onepose_jax.cli._args import UsageError, check_out, check_side, check_weights, parse
from tyro.conf import Positional, arg

COMMAND = "evaluate-matcher"
HELP = "2D-3D match precision and matches per frame of a matcher on held-out objects, beside SIFT"


@dataclass(frozen=True)
class EvaluateMatcherArgs:
    """Match the test frames of rendered objects to their object models with a 2D-3D matcher, and with SIFT
    against a SIFT SfM of the same reference images; score each match under the true pose."""

    captures: Positional[tuple[Path, ...]]
    """rendered object folders (their last sequence gives the test frames)"""
    models: tuple[Path, ...]
    """object model folders (`onepose reconstruct`'s <out>/object_model), one per capture, same order"""
    weights: Path | None = None
    """matcher checkpoint folder (`onepose train export`, `onepose convert`; None: the shipped matcher_tiny)"""
    out: Path = Path("out/evaluate_matcher")
    """output folder (match_2d3d.json, SIFT COLMAP files)"""
    side: Annotated[int | None, arg(aliases=("--size",))] = None
    """side of the query crops (None: each object model's own, the side it was built at; another is refused)"""
    frames: int = 16
    """test frames per object (evenly spaced)"""
    px: float = 3.0
    """a match is correct within this many pixels of the true projection"""
    thr: float | None = None
    """coarse match threshold (None: the checkpoint's)"""
    no_sift: bool = False
    """skip the SIFT baseline"""


def parse_args(argv: list[str]) -> EvaluateMatcherArgs:
    return parse(EvaluateMatcherArgs, argv, prog="onepose evaluate-matcher")


def run(argv: list[str]) -> int:
    args = parse_args(argv)
    if len(args.models) != len(args.captures):
        raise UsageError(f"--models names {len(args.models)} object models for {len(args.captures)} captures: "
                         "give one per capture, in the same order")
    check_side(args.side)
    check_out(args.out)
    check_weights(args.weights)
    for m in args.models:
        if not m.is_dir():
            raise FileNotFoundError(f"{m}: no such object model folder")
    from onepose_jax.eval.match_2d3d import evaluate_objects, table
    from onepose_jax.nets.checkpoint import checkpoint_sha256
    from onepose_jax.nets.pretrained import load_network, weights_path
    from onepose_jax.ops.files import atomic_write_text

    matcher, _ = load_network("matcher", args.weights)
    folder = weights_path("matcher_tiny") if args.weights is None else args.weights
    res = evaluate_objects(args.captures, args.models, matcher, args.out / "sift", side=args.side,
                           frames=args.frames, px=args.px, thr=args.thr, sift=not args.no_sift)
    res["weights"] = f"{folder.name}@sha256:{checkpoint_sha256(folder)}"
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out / "match_2d3d.json", json.dumps(res, indent=1, default=float) + "\n")
    print(table(res))
    print(f"wrote {args.out / 'match_2d3d.json'}")
    return 0
