"""`onepose evaluate`: match quality of a LoFTR checkpoint against SIFT on held-out pairs with exact geometry.

Runs the eval/match_quality protocol (docs/match_quality.md) in one process, every matcher on the same pairs
(`eval.match_eval`): rendered view pairs of held-out objects (10-40
degrees apart, object-centric crops), homography warps of held-out photographs, and the Middlebury stereo
pair. Rendered pairs are also broken down per object and per texture class (textured / low-texture). Without
`--captures` the bundled validation objects (never seen in training) are rendered first into
`<out>/captures`, or reused when already there.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

from onepose_jax.cli._args import UsageError, check_out, check_side, check_weights, parse
from tyro.conf import arg

COMMAND = "evaluate"
HELP = "match precision, matches per pair and pose AUC of LoFTR vs SIFT on held-out pairs (per object)"


@dataclass(frozen=True)
class EvaluateArgs:
    """Match quality of a LoFTR checkpoint against SIFT on held-out pairs with exact geometry (precision at
    3 px, matches per pair, pose AUC; per object and texture class). Writes <out>/report.json."""

    captures: tuple[Path, ...] = ()
    """rendered object folders (`onepose render`); none: render the bundled validation objects to <out>/captures"""
    weights: Path | None = None
    """LoFTR checkpoint folder (None: the shipped loftr_sfm_tiny weights)"""
    side: Annotated[int, arg(aliases=("--size",))] = 192
    """square image side of the pairs, a positive multiple of 8"""
    rendered: int = 100
    """rendered pairs"""
    homography: int = 30
    """photo homography pairs"""
    no_stereo: bool = False
    """leave out the Middlebury stereo pair"""
    no_sift: bool = False
    """leave out the SIFT baseline"""
    thr: tuple[float, ...] = ()
    """LoFTR coarse match threshold(s), one LoFTR row per value (none: the checkpoint's)"""
    pictures: bool = False
    """draw each matcher's matches on the first rendered pair of each object to <out>/pictures/ (green: < 3 px)"""
    seed: int = 1
    """pair-set seed (training validates on 0)"""
    out: Path = Path("out/evaluate")
    """output folder"""


def parse_args(argv: list[str]) -> EvaluateArgs:
    return parse(EvaluateArgs, argv, prog="onepose evaluate")


def check(args: EvaluateArgs) -> None:
    """The command line's checks that need no heavy import (UsageError / FileNotFoundError / CaptureError):
    the flags, then every capture frame (decoded, sizes and poses checked)."""
    check_side(args.side, minimum=8)
    check_out(args.out)
    if args.rendered == 0 and args.homography == 0 and args.no_stereo:
        raise UsageError("nothing to evaluate: --rendered 0, --homography 0 and --no-stereo leave no pair")
    for name in ("rendered", "homography"):
        if getattr(args, name) < 0:
            raise UsageError(f"--{name} must be >= 0, got {getattr(args, name)}")
    check_weights(args.weights)
    missing = [str(d) for d in args.captures if not (d / "render.json").is_file()]
    if missing:
        raise FileNotFoundError(f"not rendered object folders (no render.json): {', '.join(missing)}")
    if args.captures:  # every frame decoded and checked now: bad input fails before a model loads or compiles
        from onepose_jax.data.views import RenderedViews

        RenderedViews(args.captures)


def run(argv: list[str]) -> int:
    args = parse_args(argv)
    check(args)
    from onepose_jax.eval import match_eval as me
    from onepose_jax.eval import match_quality as mq
    from onepose_jax.nets.pretrained import load_network

    model, _ = load_network("loftr", args.weights)  # before rendering: a bad checkpoint fails fast
    args.out.mkdir(parents=True, exist_ok=True)
    captures = list(args.captures)
    if not captures:
        from onepose_jax.data.synth import load_bundled

        bundled = load_bundled("default")
        captures = [d for d, _ in me.render_objects(bundled, bundled.split("val"), args.out / "captures")]
    matchers = me.make_matchers(model, args.thr, sift=not args.no_sift)

    t0 = time.perf_counter()
    sets = me.pair_sets(captures, rendered=args.rendered, homography=args.homography, stereo=not args.no_stereo,
                        seed=args.seed, size=args.side)
    result = me.run_match_eval(captures, matchers, sets, pictures=(
        (lambda m, obj: args.out / "pictures" / f"{m}_{obj}.png") if args.pictures else None))
    report = result.report
    report["settings"] = {"captures": [str(c) for c in captures], "weights": str(args.weights or "shipped"),
                          "side": args.side, "seed": args.seed, "seconds": time.perf_counter() - t0}
    mq.write_report(report, args.out / "report.json")
    print(f"\n{result.table()}")
    print(f"\nwrote {args.out / 'report.json'} ({report['settings']['seconds']:.0f} s)")
    return 0
