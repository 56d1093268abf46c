"""`onepose demo`: the main job on the bundled default set, end to end on the CPU.

Renders one bundled validation object (never seen in training) with exact ground truth, matches held-out view
pairs 10-40 degrees apart with our shipped LoFTR weights and with OpenCV SIFT in the same run, and writes a
picture of the matches (green = reprojection error under 3 px from the ground-truth depth, red = wrong) plus
the figures as JSON. Later stages (SfM, 2D-3D pose estimation) extend this command.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

COMMAND = "demo"
HELP = "render a bundled object, match view pairs with the shipped LoFTR and SIFT, write pictures + figures"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="onepose demo", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default: out/demo)")
    p.add_argument("--object", default="book",
                   help="bundled validation object to render (default: book; others: domino, stone, whitemug, vase)")
    p.add_argument("--pairs", type=int, default=8, help="number of held-out view pairs (default: 8)")
    p.add_argument("--size", type=int, default=256, help="square image side for matching, multiple of 8")
    p.add_argument("--weights", type=Path, default=None,
                   help="a LoFTR checkpoint folder written by `onepose convert`/`onepose train` "
                        "(default: the shipped loftr_sfm_tiny weights)")
    p.add_argument("--seed", type=int, default=0)
    return p


def _pick_object(name: str):
    """A bundled validation object: never seen by the shipped weights."""
    from onepose_jax.data.synth import load_bundled

    bundled = load_bundled("default")
    for obj in bundled.split("val"):
        if obj.spec.name == name:
            return bundled, obj
    names = ", ".join(o.spec.name for o in bundled.split("val"))
    raise SystemExit(f"onepose demo: {name!r} is not a bundled validation object (choose from: {names})")


def run(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    if args.size % 8:
        raise SystemExit(f"onepose demo: --size must be a multiple of 8, got {args.size}")
    import numpy as np
    from onepose_jax.eval import match_quality as mq
    from onepose_jax.eval.pictures import write_png
    from onepose_jax.nets.checkpoint import load_model
    from onepose_jax.nets.pretrained import load_loftr

    bundled, obj = _pick_object(args.object)
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    obj_dir = out / "capture" / obj.dir_name
    bundled.render(obj, obj_dir)
    t_render = time.perf_counter() - t0
    print(f"rendered {obj.dir_name} ({obj.split} object) into {obj_dir} in {t_render:.1f} s")

    model, config = load_model(args.weights) if args.weights else load_loftr()
    pairs = mq.heldout_pairs([obj_dir], args.pairs, args.seed, size=args.size)
    matchers = {"loftr": mq.loftr_matcher(model), "sift": mq.sift_matcher()}
    figures, first = {}, {}
    for name, match in matchers.items():
        records = [mq.evaluate_pair(match, pair) for pair in pairs]
        figures[name] = mq.summarize(records)
        first[name] = match(np.asarray(pairs[0]["image0"]), np.asarray(pairs[0]["image1"]))
    for name, (k0, k1, _) in first.items():
        write_png(out / f"matches_{name}.png", mq.draw_pair_matches(pairs[0], k0, k1))

    summary = {"object": obj.dir_name, "split": obj.split, "pairs": args.pairs, "size": args.size,
               "loftr_config": type(config).__name__, "render_seconds": t_render, "figures": figures}
    tmp = out / "summary.json.tmp"
    tmp.write_text(json.dumps(summary, indent=1, default=float))
    tmp.replace(out / "summary.json")
    print(f"\n{'matcher':<8} {'precision@3px':>14} {'matches/pair':>13} {'AUC@5':>7} {'AUC@10':>7} {'AUC@20':>7}")
    for name, f in figures.items():
        aucs = " ".join(f"{f.get(k, float('nan')):>7.3f}" for k in ("auc@5", "auc@10", "auc@20"))
        print(f"{name:<8} {f['precision']:>14.3f} {f['matches_per_pair']:>13.1f} {aucs}")
    print(f"\nwrote {out / 'matches_loftr.png'}, {out / 'matches_sift.png'} and {out / 'summary.json'}")
    return 0
