"""`onepose demo`: the main job, one-shot object pose estimation end to end on the CPU.

Renders one bundled validation object (never seen in training: its mesh, textures and backdrops are held out)
with exact ground truth: a reference sequence and a test sequence in another scene under other lighting. Then,
as a user with a phone capture of an object would:

1. `onepose reconstruct`'s keypoint-free SfM of the reference sequence with the shipped LoFTR (known poses)
   -> an object model (`sfm.reconstruct`);
2. `onepose estimate` of the test sequence against it with the shipped 2D-3D matcher, PnP-RANSAC and the
   pose refinement, beside the SIFT baseline (a SIFT SfM of the same reference images, 2D-3D ratio matching,
   the same PnP) in the same run;
3. the table of both (cm-degree, ADD, Proj2D, ms per frame), the box pictures and the success-rate curves.

Steps 1-3 are `eval.pose_eval.run_pose_eval`, the pipeline of `onepose evaluate-poses` (all validation objects).
The same stages run on any capture in the OnePose layout with `onepose reconstruct` and `onepose estimate`.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

from onepose_jax.cli._args import UsageError, check_out, check_side, check_weights, parse
from tyro.conf import arg

COMMAND = "demo"
HELP = "render a held-out object, reconstruct it, estimate its poses in a test sequence (ours and SIFT)"


@dataclass(frozen=True)
class DemoArgs:
    """Render a bundled validation object, reconstruct it from its reference sequence, estimate its pose in
    every frame of its test sequence with the shipped matcher and with SIFT; print the table and write
    <out>/summary.json, <out>/<method>/results.json, <out>/estimate/<object>/<method>/pictures/*.png and
    <out>/cm_degree_curve.png."""

    out: Path = Path("out/demo")
    """output folder (capture/, models/, estimate/, <method>/, summary.json)"""
    object: str = "book"
    """bundled validation object to render (others: domino, stone, whitemug, vase)"""
    side: Annotated[int | None, arg(aliases=("--size",))] = None
    """side the reference and query crops are matched at, a multiple of 8 and >= 64 (None: the side the 2D-3D
    matcher was trained at, 256 for the shipped one)"""
    preset: Literal["bundled", "small", "tiny"] = "bundled"
    """render preset: the bundled set's own (16 reference views, 16 test frames, 512 px crops), 'small'
    (12 views, 4 test frames) or 'tiny' (also 64 px crops: a smoke test)"""
    weights: Path | None = None
    """2D-3D matcher checkpoint folder (None: the shipped matcher_tiny)"""
    loftr_weights: Path | None = None
    """LoFTR checkpoint folder for the SfM (None: the shipped loftr_sfm_tiny)"""
    no_sift: bool = False
    """skip the SIFT baseline"""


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
    check_side(args.side)
    check_out(args.out)
    check_weights(args.weights)
    check_weights(args.loftr_weights)
    bundled, obj = _pick_object(args.object)
    if args.preset != "bundled":
        import dataclasses

        bundled = dataclasses.replace(bundled, preset=args.preset)
    from onepose_jax.data.onepose import read_object
    from onepose_jax.eval.match_eval import render_objects
    from onepose_jax.eval.pose_eval import run_pose_eval
    from onepose_jax.eval.report import methods_table
    from onepose_jax.nets.pretrained import build_side, load_network
    from onepose_jax.ops.files import atomic_write_text

    t_start = time.perf_counter()
    loftr, _ = load_network("loftr", args.loftr_weights)  # before rendering: a bad checkpoint fails fast
    net, _ = load_network("matcher", args.weights)
    side = build_side(args.side, args.weights)
    out = args.out
    [(obj_dir, t_render)] = render_objects(bundled, [obj], out / "capture", reuse=False)
    seqs = read_object(obj_dir).sequence_dirs
    result = run_pose_eval([obj_dir], out, net, loftr, side=side, sift=not args.no_sift,
                           force=True)
    summaries = result.summaries
    figures = {m: {"rates": s.mean_over_objects, "frames": sum(s.frames_per_object.values()),
                   "failed": sum(s.failed_per_object.values()),
                   "ms_per_frame": 1000 * sum(s.mean_time_s.values()) / len(s.mean_time_s)}
               for m, s in summaries.items()}
    summary = {"object": obj.dir_name, "split": obj.split, "preset": bundled.preset, "side": side,
               "reference_sequence": seqs[0].name, "test_sequence": seqs[-1].name,
               "points": result.points[obj.dir_name],
               "seconds": {"render": t_render, **result.seconds[obj.dir_name], "total": time.perf_counter() - t_start},
               "figures": figures}
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=1) + "\n")
    print(f"\n{obj.dir_name}, test sequence {seqs[-1].name} ({figures['ours']['frames']} frames):\n")
    print(methods_table(summaries))
    pictures = out / "estimate" / obj.dir_name
    print(f"\nwrote {out / 'summary.json'}, the box pictures in {pictures}/<method>/pictures/ and "
          f"{out / 'cm_degree_curve.png'} ({summary['seconds']['total']:.0f} s in all)")
    return 0
