"""`onepose demo`: the main job on the bundled default set, end to end on the CPU.

Renders one bundled validation object (never seen in training) with exact ground truth, matches held-out view
pairs 10-40 degrees apart with our shipped LoFTR weights and with OpenCV SIFT in the same run, and writes a
picture of the matches (green = reprojection error under 3 px from the ground-truth depth, red = wrong) plus
the figures as JSON. It is `onepose evaluate`'s pipeline (`eval.match_eval`) on one object with fewer pairs
and rendered pairs only. Later stages (SfM, 2D-3D pose estimation) extend this command.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from onepose_jax.cli._args import UsageError, check_weights, parse

COMMAND = "demo"
HELP = "render a bundled object, match view pairs with the shipped LoFTR and SIFT, write pictures + figures"


@dataclass(frozen=True)
class DemoArgs:
    """Render a bundled validation object, match held-out view pairs with the shipped LoFTR and with SIFT,
    write <out>/matches_loftr.png, <out>/matches_sift.png and <out>/summary.json."""

    out: Path = Path("out/demo")
    """output folder"""
    object: str = "book"
    """bundled validation object to render (others: domino, stone, whitemug, vase)"""
    pairs: int = 8
    """number of held-out view pairs"""
    size: int = 256
    """square image side for matching, a positive multiple of 8"""
    weights: Path | None = None
    """LoFTR checkpoint folder (`onepose convert`, `onepose train export`; None: the shipped loftr_sfm_tiny)"""
    seed: int = 0
    """pair-set seed"""


def parse_args(argv: list[str]) -> DemoArgs:
    return parse(DemoArgs, argv, prog="onepose demo")


def _pick_object(name: str):
    """A bundled validation object: never seen by the shipped weights."""
    from onepose_jax.data.synth import load_bundled

    bundled = load_bundled("default")
    for obj in bundled.split("val"):
        if obj.spec.name == name:
            return bundled, obj
    names = ", ".join(o.spec.name for o in bundled.split("val"))
    raise UsageError(f"--object {name!r} is not a bundled validation object (choose from: {names})")


def run(argv: list[str]) -> int:
    args = parse_args(argv)
    if args.size % 8 or args.size <= 0:
        raise UsageError(f"--size must be a positive multiple of 8, got {args.size}")
    if args.pairs < 1:
        raise UsageError(f"--pairs must be >= 1, got {args.pairs}")
    check_weights(args.weights)
    bundled, obj = _pick_object(args.object)
    from onepose_jax.eval import match_eval as me

    model, config = me.load_loftr_model(args.weights)  # before rendering: a bad checkpoint fails fast
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    [(obj_dir, t_render)] = me.render_objects(bundled, [obj], out / "capture", reuse=False)
    matchers = me.make_matchers(model)
    sets = me.pair_sets([obj_dir], rendered=args.pairs, homography=0, stereo=False, seed=args.seed, size=args.size)
    result = me.run_match_eval([obj_dir], matchers, sets, pictures=lambda m, _obj: out / f"matches_{m}.png")

    figures = {name: per_set["rendered"] for name, per_set in result.report["results"].items()}
    summary = {"object": obj.dir_name, "split": obj.split, "pairs": args.pairs, "size": args.size,
               "loftr_config": type(config).__name__, "render_seconds": t_render, "figures": figures}
    tmp = out / "summary.json.tmp"
    tmp.write_text(json.dumps(summary, indent=1, default=float))
    tmp.replace(out / "summary.json")
    print(f"\n{result.summary('rendered')}")
    print(f"\nwrote {', '.join(str(p) for p in result.pictures)} and {out / 'summary.json'}")
    return 0
