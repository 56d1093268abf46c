"""`onepose evaluate`: match quality of a LoFTR checkpoint against SIFT on held-out pairs with exact geometry.

Runs the eval/match_quality protocol (docs/match_quality.md) in one process, every matcher on the same pairs:
rendered view pairs of held-out objects (10-40 degrees apart, object-centric crops), homography warps of
held-out photographs, and the Middlebury stereo pair. Rendered pairs are also broken down per object and per
texture class (textured / low-texture). Without `--captures` the bundled validation objects (never seen in
training) are rendered first into `<out>/captures`, or reused when already there.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

COMMAND = "evaluate"
HELP = "match precision, matches per pair and pose AUC of LoFTR vs SIFT on held-out pairs (per object)"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="onepose evaluate", description=__doc__.split("\n\n")[0])
    p.add_argument("--captures", nargs="+", type=Path, default=None,
                   help="rendered object folders (`onepose render` output); default: render the bundled "
                        "validation objects into <out>/captures")
    p.add_argument("--weights", type=Path, default=None,
                   help="LoFTR checkpoint folder (default: the shipped loftr_sfm_tiny weights)")
    p.add_argument("--size", type=int, default=192, help="square image side, multiple of 8 (default: 192)")
    p.add_argument("--rendered", type=int, default=100, help="rendered pairs (default: 100)")
    p.add_argument("--homography", type=int, default=30, help="photo homography pairs (default: 30)")
    p.add_argument("--no-stereo", action="store_true", help="leave out the Middlebury stereo pair")
    p.add_argument("--no-sift", action="store_true", help="leave out the SIFT baseline")
    p.add_argument("--thr", type=float, nargs="+", default=None,
                   help="LoFTR coarse match threshold(s); one LoFTR row per value (default: the checkpoint's)")
    p.add_argument("--pictures", action="store_true",
                   help="also draw each matcher's matches on the first rendered pair of every object "
                        "(<out>/pictures/<matcher>_<object>.png; green = under 3 px, red = wrong)")
    p.add_argument("--seed", type=int, default=1, help="pair-set seed (default: 1; training validates on 0)")
    p.add_argument("--out", type=Path, default=Path("out/evaluate"), help="output folder (default: out/evaluate)")
    return p


def _bundled_val_captures(out: Path) -> list[Path]:
    from onepose_jax.data.synth import load_bundled

    bundled = load_bundled("default")
    dirs = []
    for obj in bundled.split("val"):
        d = out / obj.dir_name
        if not (d / "render.json").is_file():
            t0 = time.perf_counter()
            bundled.render(obj, d)
            print(f"rendered {obj.dir_name} in {time.perf_counter() - t0:.1f} s", flush=True)
        dirs.append(d)
    return dirs


def _fmt(figures: dict) -> str:
    aucs = " ".join(f"{figures[k]:>6.3f}" if k in figures else f"{'-':>6}" for k in ("auc@5", "auc@10", "auc@20"))
    return (f"{figures['n_pairs']:>5} {figures['precision']:>9.3f} {figures['precision_pooled']:>7.3f} "
            f"{figures['precision_strict']:>7.3f} {figures['matches_per_pair']:>8.1f} {aucs}")


HEADER = (f"{'pairs':>5} {'precision':>9} {'pooled':>7} {'at 1px':>7} {'matches':>8} {'AUC@5':>6} {'AUC@10':>6} "
          f"{'AUC@20':>6}")


def run(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    if args.size % 8 or args.size <= 0:
        raise SystemExit(f"onepose evaluate: --size must be a positive multiple of 8, got {args.size}")
    for name in ("rendered", "homography"):
        if getattr(args, name) < 0:
            raise SystemExit(f"onepose evaluate: --{name} must be >= 0")
    if args.captures:
        missing = [str(d) for d in args.captures if not (d / "render.json").is_file()]
        if missing:
            raise SystemExit(f"onepose evaluate: not rendered object folders (no render.json): {missing}")
    import numpy as np
    from onepose_jax.eval import match_quality as mq
    from onepose_jax.nets.checkpoint import load_model
    from onepose_jax.nets.pretrained import load_loftr

    args.out.mkdir(parents=True, exist_ok=True)
    captures = list(args.captures) if args.captures else _bundled_val_captures(args.out / "captures")
    classes = mq.texture_classes(captures)
    model, _ = load_model(args.weights) if args.weights else load_loftr()
    model.eval()
    matchers = {}
    for thr in args.thr or [None]:
        matchers["loftr" if thr is None else f"loftr@{thr:g}"] = mq.loftr_matcher(model, thr)
    if not args.no_sift:
        matchers["sift"] = mq.sift_matcher()

    t0 = time.perf_counter()
    sets = mq.standard_pair_sets(captures, args.rendered, args.homography, seed=args.seed, size=args.size,
                                 stereo=not args.no_stereo)
    sets = {k: v for k, v in sets.items() if v}
    report = mq.evaluate_matchers(matchers, sets)
    report["breakdown"] = {m: mq.breakdown(per_set["rendered"], classes)
                           for m, per_set in report["per_pair"].items() if "rendered" in per_set}
    report["settings"] = {"captures": [str(c) for c in captures], "weights": str(args.weights or "shipped"),
                          "size": args.size, "seed": args.seed, "seconds": time.perf_counter() - t0}
    if args.pictures and "rendered" in sets:
        from onepose_jax.eval.pictures import write_png

        first = {}
        for pair in sets["rendered"]:
            first.setdefault(mq.object_of(pair), pair)
        for m, match in matchers.items():
            for obj, pair in sorted(first.items()):
                k0, k1, _ = match(np.asarray(pair["image0"]), np.asarray(pair["image1"]))
                write_png(args.out / "pictures" / f"{m}_{obj}.png", mq.draw_pair_matches(pair, k0, k1))
    mq.write_report(report, args.out / "report.json")

    width = max(len(m) for m in matchers) + 2
    print(f"\n{'matcher':<{width}} {'set':<36} {HEADER}")
    for m, per_set in report["results"].items():
        for set_name, fig in per_set.items():
            print(f"{m:<{width}} {set_name:<36} {_fmt(fig)}")
    for m, b in report["breakdown"].items():
        for group in ("classes", "objects"):
            for name, fig in b[group].items():
                print(f"{m:<{width}} {'rendered/' + name:<36} {_fmt(fig)}")
    print(f"\nwrote {args.out / 'report.json'} ({report['settings']['seconds']:.0f} s)")
    return 0
