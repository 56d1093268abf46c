"""`onepose render`: render a set of objects into OnePose-layout captures with exact ground truth."""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

COMMAND = "render"
HELP = "render synthetic captures (reference + test sequence per object) with exact poses, depth and masks"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="onepose render", description=__doc__)
    p.add_argument("--out", required=True, type=Path, help="output folder (one OnePose object folder per object)")
    p.add_argument("--set", default="default", help="bundled object set (data/bundled/<set>.json)")
    p.add_argument("--objects", default=None,
                   help="comma-separated object names of the set (default: all); 'train' or 'val' pick a split")
    p.add_argument("--frames", type=int, default=None, help="frames per sequence (default: the preset's)")
    p.add_argument("--test-frames", type=int, default=None,
                   help="frames of each test sequence (default: the preset's; the preset's default is --frames)")
    p.add_argument("--jobs", "-j", type=int, default=None,
                   help="worker processes, one object at a time each (default: one per CPU, fewer for "
                        "small sets: starting one costs about 1.5 CPU-s); the files do not depend on it")
    p.add_argument("--crop-depth", action="store_true",
                   help="also write depth_crop/ and mask_crop/ (depth and mask at the crops, K_crop)")
    p.add_argument("--seed", type=int, default=None, help="seed (default: the set's); same seed, same files")
    p.add_argument("--preset", default=None, help="capture preset: default, small or tiny (default: the set's)")
    p.add_argument("--supersample", type=int, default=None, help="colour anti-aliasing factor (default: preset)")
    p.add_argument("--crop-style", choices=("reference", "render"), default=None,
                   help="reference: black outside the box as the reference crop; render: scene content")
    p.add_argument("--no-degrade", action="store_true", help="no noise, blur or exposure changes")
    p.add_argument("--no-occluder", action="store_true", help="no occluding post in the test sequences")
    return p


def run(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    from onepose_jax.data.synth import PRESETS, load_bundled, render_set

    bundle = load_bundled(args.set)
    preset = args.preset or bundle.preset
    if preset not in PRESETS:
        print(f"onepose render: unknown preset {preset!r}; known: {sorted(PRESETS)}")
        return 2
    config = PRESETS[preset]
    changes = {}
    if args.frames is not None:
        changes["frames"] = args.frames
        if args.test_frames is None and config.test_frames is not None:
            changes["test_frames"] = args.frames  # --frames alone sets both sequences
    if args.test_frames is not None:
        changes["test_frames"] = args.test_frames
    if args.crop_depth:
        changes["crop_depth"] = True
    if args.supersample is not None:
        changes["supersample"] = args.supersample
    if args.crop_style is not None:
        changes["crop_style"] = args.crop_style
    if args.no_degrade:
        changes["degrade"] = 0.0
    if args.no_occluder:
        changes["occluder_test"] = False
    try:
        config = replace(config, **changes)
    except ValueError as err:
        print(f"onepose render: {err}")
        return 2
    objects = list(bundle.objects)
    if args.objects:
        names = [n.strip() for n in args.objects.split(",") if n.strip()]
        by_name = {o.spec.name: o for o in objects}
        picked = []
        for n in names:
            if n in ("train", "val"):
                picked += bundle.split(n)
            elif n in by_name:
                picked.append(by_name[n])
            else:
                print(f"onepose render: no object {n!r} in set {bundle.name!r}; known: {', '.join(by_name)}")
                return 2
        objects = list(dict.fromkeys(picked))
    seed = bundle.seed if args.seed is None else args.seed
    if args.jobs is not None and args.jobs < 1:
        print(f"onepose render: --jobs must be >= 1, got {args.jobs}")
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    start = time.perf_counter()
    rows = []
    for obj, summary in render_set(objects, out, seed=seed, config=config, jobs=args.jobs):
        summary.update(split=obj.split, textured=obj.spec.textured)
        rows.append(summary)
        seqs = ", ".join(f"{s['sequence']} {s['frames']}f {s['background']}/{s['lighting']}"
                         f"{' +occluder' if s['occluder'] else ''}" for s in summary["sequences"])
        print(f"{obj.dir_name:<28} {obj.split:<5} {'textured' if obj.spec.textured else 'low-tex':<8} "
              f"box {'x'.join(f'{v * 100:.1f}' for v in summary['extent_m'])} cm  {seqs}  {summary['seconds']:.1f}s",
              flush=True)
    total = time.perf_counter() - start
    split = {k: [o.dir_name for o in objects if o.split == k] for k in ("train", "val")}
    manifest = {"set": bundle.name, "seed": seed, "preset": preset, "split": split, "objects": rows,
                "seconds": round(total, 2)}
    tmp = out / "render_summary.json.tmp"
    tmp.write_text(json.dumps(manifest, indent=1))
    tmp.replace(out / "render_summary.json")
    frames = sum(s["frames"] for r in rows for s in r["sequences"])
    print(f"wrote {len(rows)} objects ({len(split['train'])} train, {len(split['val'])} val), {frames} frames "
          f"to {out} in {total:.1f} s; split and summary in {out / 'render_summary.json'}")
    return 0
