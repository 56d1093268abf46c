"""`onepose bench nets|pose|sfm`: time our jitted networks (nets), the matcher plus PnP per frame with trained
weights (pose) or the SfM's stages on a finished reconstruction (sfm) against the torch reference, side by side in
one process.

Pins the CPU affinity and torch's thread count before jax starts (XLA sizes its CPU thread pool from the
affinity), runs the cases of `onepose_jax.bench`, prints one block per case and a markdown table, and
optionally writes everything as JSON (atomically).
"""

from __future__ import annotations

import json
import os
import shlex
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

from onepose_jax.cli._args import UsageError, check_side, check_weights, parse
from tyro.conf import Positional, arg

COMMAND = "bench"
HELP = "benchmark our jitted networks against the torch reference (speed, FLOP/s, output agreement)"


@dataclass(frozen=True)
class BenchArgs:
    """Side-by-side speed benchmark of our jitted networks and the torch reference (same weights, inputs and
    threads, interleaved runs; docs/benchmarks.md)."""

    what: Positional[Literal["nets", "pose", "sfm"]]
    """what to benchmark: nets = the matcher and LoFTR networks (random weights, synthetic inputs); pose = the
    matcher plus PnP per frame with trained weights on an object model's query frames (needs --model and
    --sequence); sfm = the SfM's coarse matching, fine matching and depth solve on a finished `onepose
    reconstruct` folder (needs --model; the reference checkout needs its submodules/LoFTR)"""
    reference_repo: Path | None = None
    """checkout of zju3dv/OnePose_Plus_Plus (model code) for the matcher's reference"""
    threads: int | None = None
    """CPU threads for both sides (None: every CPU this process may use)"""
    repeats: int | None = None
    """timed runs per side (median reported; None: 5, and 1 for sfm, whose rounds are whole stages)"""
    warmup: int = 1
    """untimed runs per side before timing"""
    points: tuple[int, ...] = (2000, 15000)
    """3D point counts of the matcher"""
    thresholds: tuple[str, ...] = ("config", "0")
    """coarse thresholds: 'config' (matcher 0.1, LoFTR 0.2) and/or numbers (0: every mutual nearest neighbour)"""
    dtype: Literal["float32", "bfloat16"] = "float32"
    """our compute dtype of convs and linear layers (norms and softmax stay float32)"""
    precision: Literal["default", "high", "highest"] = "default"
    """jax default matmul precision of our side (parity tests use highest)"""
    max_matches: Literal["auto", "default"] | int = "auto"
    """our match slots K: auto (bucket of the reference's match count), default (config's min(L, S)) or K"""
    models: tuple[Literal["matcher", "loftr"], ...] = ("matcher", "loftr")
    """which networks"""
    no_stages: bool = False
    """skip the per-stage timings"""
    json: Path | None = None
    """write the results here as JSON"""
    model: Path | None = None
    """pose: object model folder (`onepose reconstruct`'s <out> or <out>/object_model); sfm: `onepose
    reconstruct`'s <out> (its report.json and stages/)"""
    sequence: Path | None = None
    """pose: query sequence folder (its gt-box `color/` crops)"""
    weights: Path | None = None
    """pose: matcher checkpoint folder (None: the shipped matcher_tiny)"""
    frames: int = 4
    """pose: evenly spaced query frames"""
    side: Annotated[int | None, arg(aliases=("--size",))] = None
    """pose: side of the query crops (None: the object model's, the side it was built at; another is refused)"""
    capture: Path | None = None
    """sfm: the captured object folder (None: the one the run's report.json names)"""
    pairs: int | None = None
    """sfm: coarse-match only the first this many of the run's pairs (None: all)"""
    loftr_weights: Path | None = None
    """sfm: LoFTR checkpoint folder, the one the reconstruction used (None: the shipped loftr_sfm_tiny)"""


def parse_args(argv: list[str]) -> BenchArgs:
    return parse(BenchArgs, argv, prog="onepose bench")


def _finish(args: BenchArgs, argv: list[str], out: dict, threads: dict, table: str) -> int:
    """Record the threads and the command in the results, print the table, write the JSON if asked."""
    from onepose_jax.ops.files import atomic_write_bytes

    out.update(threads=threads, command=shlex.join(["onepose", "bench", *argv]))
    print(table)
    if args.json is not None:
        atomic_write_bytes(args.json, json.dumps(out, indent=1, default=float).encode())
        print(f"wrote {args.json}")
    return 0


def run(argv: list[str]) -> int:
    args = parse_args(argv)
    if args.repeats is not None and args.repeats < 1:
        raise UsageError(f"--repeats must be >= 1, got {args.repeats}")
    if args.what == "pose":
        return _run_pose(args, argv)
    if args.what == "sfm":
        return _run_sfm(args, argv)
    if isinstance(args.max_matches, int) and args.max_matches <= 0:
        raise UsageError(f"--max-matches must be auto, default or a positive number, got {args.max_matches}")
    if not args.models or not args.points or not args.thresholds:
        raise UsageError("--models, --points and --thresholds need at least one value each")
    if "matcher" in args.models and args.reference_repo is None:
        raise UsageError("the matcher benchmark needs --reference-repo (or pass --models loftr)")
    if args.reference_repo is not None:
        _check_reference(args.reference_repo)
    from onepose_jax.bench.runner import pin_threads, require_torch

    require_torch()

    threads = pin_threads(args.threads)  # before jax starts its CPU backend
    from onepose_jax.bench.runner import BenchSettings, markdown_table, run_benchmarks

    settings = BenchSettings(repeats=args.repeats or 5, warmup=args.warmup, points=args.points,
                             thresholds=args.thresholds, dtype=args.dtype, precision=args.precision,
                             max_matches=None if args.max_matches == "default" else args.max_matches,
                             models=args.models, stages=not args.no_stages)
    print(f"[bench] CPUs {threads['cpus']}, torch threads {threads.get('torch_threads')}, "
          f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}", flush=True)
    out = run_benchmarks(settings, args.reference_repo, log=lambda s: print(s, flush=True))
    return _finish(args, argv, out, threads, markdown_table(out))


def _check_reference(repo: Path) -> None:
    if not (repo / "src" / "models" / "OnePosePlus").is_dir():
        raise NotADirectoryError(f"{repo} is not a OnePose_Plus_Plus checkout (src/models/OnePosePlus is missing)")


def _run_sfm(args: BenchArgs, argv: list[str]) -> int:
    if args.reference_repo is None or args.model is None:
        raise UsageError("bench sfm needs --reference-repo and --model")
    _check_reference(args.reference_repo)
    if args.pairs is not None and args.pairs < 1:
        raise UsageError(f"--pairs must be >= 1, got {args.pairs}")
    check_weights(args.loftr_weights)
    from onepose_jax.bench.runner import pin_threads

    threads = pin_threads(args.threads)  # before jax starts its CPU backend
    from onepose_jax.bench.sfm import bench_sfm, markdown_summary
    from onepose_jax.nets.pretrained import load_network

    loftr, _ = load_network("loftr", args.loftr_weights)
    out = bench_sfm(args.reference_repo, loftr, args.model, capture=args.capture, max_pairs=args.pairs,
                    repeats=args.repeats or 1, warmup=args.warmup, log=lambda s: print(s, flush=True))
    return _finish(args, argv, out, threads, markdown_summary(out))


def _run_pose(args: BenchArgs, argv: list[str]) -> int:
    if args.reference_repo is None or args.model is None or args.sequence is None:
        raise UsageError("bench pose needs --reference-repo, --model and --sequence")
    _check_reference(args.reference_repo)
    if args.frames < 1:
        raise UsageError(f"--frames must be >= 1, got {args.frames}")
    check_side(args.side)
    from onepose_jax.bench.runner import pin_threads

    threads = pin_threads(args.threads)  # before jax starts its CPU backend
    from onepose_jax.bench.pose import bench_pose, markdown_summary
    from onepose_jax.bench.runner import BenchSettings
    from onepose_jax.nets.pretrained import load_network
    from onepose_jax.sfm.object_model import ObjectModel

    model_dir = args.model / "object_model" if (args.model / "object_model").is_dir() else args.model
    model = ObjectModel.load(model_dir)
    net, _ = load_network("matcher", args.weights)
    settings = BenchSettings(repeats=args.repeats or 5, warmup=args.warmup, dtype=args.dtype, precision=args.precision,
                             max_matches=None if args.max_matches == "default" else args.max_matches,
                             stages=not args.no_stages)
    out = bench_pose(args.reference_repo, net, model, args.sequence, frames=args.frames, side=args.side,
                     settings=settings, log=lambda s: print(s, flush=True))
    return _finish(args, argv, out, threads, markdown_summary(out))
