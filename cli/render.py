"""`onepose render`: render a set of objects into OnePose-layout captures with exact ground truth."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Annotated, Literal

from onepose_jax.cli._args import UsageError, check_out, parse
from tyro.conf import arg

COMMAND = "render"
HELP = "render synthetic captures (reference + test sequence per object) with exact poses, depth and masks"


@dataclass(frozen=True)
class RenderArgs:
    """Render a set of objects into OnePose-layout captures with exact ground truth (docs/rendering.md).

    Unset options take the capture preset's value (`data.synth.PRESETS`); same arguments and seed, same files.
    """

    out: Path
    """output folder (one OnePose object folder per object)"""
    set: str = "default"
    """bundled object set (data/bundled/<set>.json)"""
    objects: str | None = None
    """comma-separated object names of the set (None: all); 'train' or 'val' pick a split"""
    frames: int | None = None
    """frames per sequence (None: the preset's)"""
    test_frames: int | None = None
    """frames of each test sequence (None: the preset's; its default is --frames)"""
    jobs: Annotated[int | None, arg(aliases=("-j",))] = None
    """worker processes, one object each at a time (None: one per CPU, fewer for small sets); same files"""
    crop_depth: bool = False
    """also write depth_crop/ and mask_crop/ (depth and mask at the crops, K_crop)"""
    seed: int | None = None
    """seed (None: the set's); same seed, same files"""
    preset: str | None = None
    """capture preset of data.synth.PRESETS: default, small or tiny (None: the set's)"""
    supersample: int | None = None
    """colour anti-aliasing factor (None: the preset's)"""
    crop_style: Literal["reference", "render"] | None = None
    """reference: black outside the box as the reference crop; render: scene content"""
    no_degrade: bool = False
    """no noise, blur or exposure changes"""
    no_occluder: bool = False
    """no occluding post in the test sequences"""
    relight: int = 0
    """instead of the captures, write this many re-renders of each object's reference sequence (same camera
    path and frames, other background, lighting and occluders: `<name>-1-relit<k>`), the 2D-3D matcher's
    lighting variants (`onepose train matcher --task.relit`); same preset and seed as the captures"""
    move: float = 0.0
    """with --relight: also move each frame's camera about the object's vertical axis by a random 1/2 to 1 times
    this many degrees either way (sequences `<name>-1-moved<k>`, viewpoints between the reference views)"""


def parse_args(argv: list[str]) -> RenderArgs:
    return parse(RenderArgs, argv, prog="onepose render")


def _config(args: RenderArgs, preset: str):
    """The capture config: the preset with the command line's changes."""
    from onepose_jax.data.synth import PRESETS

    if preset not in PRESETS:
        raise UsageError(f"unknown capture preset {preset!r}; presets: {', '.join(PRESETS)}")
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
        return replace(config, **changes)
    except ValueError as err:  # CaptureConfig's checks: a bad --frames, --test-frames, ...
        raise UsageError(str(err)) from None


def _objects(bundle, names: str | None) -> list:
    objects = list(bundle.objects)
    if not names:
        return objects
    by_name = {o.spec.name: o for o in objects}
    picked = []
    for n in (n.strip() for n in names.split(",")):
        if not n:
            continue
        if n in ("train", "val"):
            picked += bundle.split(n)
        elif n in by_name:
            picked.append(by_name[n])
        else:
            raise UsageError(f"no object {n!r} in set {bundle.name!r}; known: {', '.join(by_name)}, train, val")
    return list(dict.fromkeys(picked))


def run(argv: list[str]) -> int:
    args = parse_args(argv)
    if args.jobs is not None and args.jobs < 1:
        raise UsageError(f"--jobs must be >= 1, got {args.jobs}")
    if args.relight < 0:
        raise UsageError(f"--relight must be >= 0, got {args.relight}")
    if not 0 <= args.move <= 90:
        raise UsageError(f"--move must be in [0, 90] degrees, got {args.move}")
    if args.move and not args.relight:
        raise UsageError("--move moves the cameras of re-renders: give --relight K too")
    check_out(args.out)
    from onepose_jax.data.synth import load_bundled, render_set

    bundle = load_bundled(args.set)
    preset = args.preset or bundle.preset
    config = _config(args, preset)
    objects = _objects(bundle, args.objects)
    seed = bundle.seed if args.seed is None else args.seed
    out = args.out
    out.mkdir(parents=True, exist_ok=True)

    start = time.perf_counter()
    rows = []
    for obj, summary in render_set(objects, out, seed=seed, config=config, jobs=args.jobs,
                                     relight=args.relight, move_deg=args.move):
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
                "seconds": round(total, 2), **({"relight": args.relight} if args.relight else {}),
                **({"move_deg": args.move} if args.move else {})}
    tmp = out / "render_summary.json.tmp"
    tmp.write_text(json.dumps(manifest, indent=1))
    tmp.replace(out / "render_summary.json")
    frames = sum(s["frames"] for r in rows for s in r["sequences"])
    print(f"wrote {len(rows)} objects ({len(split['train'])} train, {len(split['val'])} val), {frames} frames "
          f"to {out} in {total:.1f} s; split and summary in {out / 'render_summary.json'}")
    return 0
