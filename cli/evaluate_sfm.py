"""`onepose evaluate-sfm`: point-cloud accuracy and completeness of our SfM (coarse, refined) and a SIFT SfM against
the true meshes of rendered captures (docs/sfm.md).

    onepose evaluate-sfm [CAPTURE ...] --out DIR [--objects NAMES] [--crop-size 256] [--side S] [--down-ratio 1] ... [--weights W]
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

from onepose_jax.cli._args import UsageError, check_out, check_side, check_weights, parse
from onepose_jax.sfm.config import ReconstructConfig
from tyro.conf import OmitArgPrefixes, Positional

COMMAND = "evaluate-sfm"
HELP = "point-cloud accuracy/completeness of our SfM (coarse, refined) and SIFT SfM against the true meshes"


@dataclass(frozen=True)
class EvaluateSfmArgs:
    """Reconstruct rendered objects (ours and a SIFT SfM with the same poses and triangulation) and score each
    cloud against the object's mesh."""

    captures: Positional[tuple[Path, ...]] = ()
    """rendered object folders (holding model.ply); none: render --objects into <out>/captures"""
    out: Path = Path("out/evaluate_sfm")
    """output folder (models, sfm_eval.json)"""
    objects: str = "cereal,duck,toy,lamp,book,domino,stone,whitemug"
    """bundled objects to render when no captures are given (comma-separated names)"""
    crop_size: int = 256
    """crop side of the rendered captures' views (a capture's own size; the SfM runs at it unless --side)"""
    frames: int = 16
    """reference views per object (rendered)"""
    sfm: Annotated[ReconstructConfig, OmitArgPrefixes] = ReconstructConfig(down_ratio=1)
    """the SfM's settings (here every reference view by default: --down-ratio 1)"""
    weights: Path | None = None
    """LoFTR checkpoint folder (None: the shipped loftr_sfm_tiny)"""
    no_progress: bool = False
    """no progress bars"""


def run(argv: list[str]) -> int:
    args = parse(EvaluateSfmArgs, argv, prog="onepose evaluate-sfm")
    check_side(args.crop_size, "--crop-size")
    check_out(args.out)
    check_weights(args.weights)
    import dataclasses

    from onepose_jax.eval.sfm_eval import evaluate_objects, table
    from onepose_jax.nets.checkpoint import checkpoint_sha256
    from onepose_jax.nets.pretrained import load_network, weights_path

    captures = list(args.captures)
    if not captures:
        from onepose_jax.data.synth import PRESETS, for_split, load_bundled, render_capture

        bundled = load_bundled("default")
        wanted = [n.strip() for n in args.objects.split(",") if n.strip()]
        by_name = {o.spec.name: o for o in bundled.objects}
        unknown = [n for n in wanted if n not in by_name]
        if unknown:
            raise UsageError(f"--objects: no bundled object {unknown} (choose from {', '.join(by_name)})")
        cfg = dataclasses.replace(PRESETS["default"], frames=args.frames, test_frames=2, crop_size=args.crop_size)
        for n in wanted:
            obj = by_name[n]
            target = args.out / "captures" / obj.dir_name
            if not (target / "render.json").is_file():
                render_capture(obj.spec, target, seed=bundled.seed, config=for_split(cfg, obj.split))
            captures.append(target)
    model, _ = load_network("loftr", args.weights)
    folder = args.weights if args.weights is not None else weights_path("loftr_sfm_tiny")
    results = evaluate_objects(captures, args.out, model, args.sfm,
                               weights_id=f"{folder.name}@sha256:{checkpoint_sha256(folder)}",
                               progress=not args.no_progress)
    print(table(results))
    print(f"\nwrote {args.out / 'sfm_eval.json'}")
    return 0
