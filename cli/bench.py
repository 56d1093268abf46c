"""`onepose bench nets`: time our jitted networks against the torch reference, side by side in one process.

Pins the CPU affinity and torch's thread count before jax starts (XLA sizes its CPU thread pool from the
affinity), runs the cases of `onepose_jax.eval.bench`, prints one block per case and a markdown table, and
optionally writes everything as JSON (atomically).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
from pathlib import Path

COMMAND = "bench"
HELP = "benchmark our jitted networks against the torch reference (speed, FLOP/s, output agreement)"


def _max_matches(text: str):
    if text in ("auto", "default"):
        return None if text == "default" else "auto"
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--max-matches must be auto, default or a positive int, got {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"--max-matches must be positive, got {value}")
    return value


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="onepose bench",
        description="Side-by-side speed benchmark of our jitted networks and the torch reference (same weights, "
                    "inputs and threads, interleaved runs).")
    p.add_argument("what", choices=("nets",), help="what to benchmark: nets = the matcher and LoFTR networks")
    p.add_argument("--reference-repo", type=Path, default=None,
                   help="checkout of zju3dv/OnePose_Plus_Plus (model code) for the matcher's reference")
    p.add_argument("--threads", type=int, default=None,
                   help="CPU threads for both sides (default: every CPU this process may use)")
    p.add_argument("--repeats", type=int, default=5, help="timed runs per side (median reported)")
    p.add_argument("--warmup", type=int, default=1, help="untimed runs per side before timing")
    p.add_argument("--points", type=int, nargs="+", default=[2000, 15000], help="3D point counts of the matcher")
    p.add_argument("--thresholds", nargs="+", default=["config", "0"],
                   help="coarse thresholds: 'config' (0.1 matcher, 0.2 LoFTR) and/or numbers (0 exercises the fine "
                        "stage: every mutual nearest neighbour matches)")
    p.add_argument("--dtype", choices=("float32", "bfloat16"), default="float32",
                   help="our compute dtype of convs and linear layers (norms and softmax stay float32)")
    p.add_argument("--precision", choices=("default", "high", "highest"), default="default",
                   help="jax default matmul precision of our side (parity tests use highest)")
    p.add_argument("--max-matches", type=_max_matches, default="auto",
                   help="our static match slots K: auto = bucket of the reference's match count (equal work), "
                        "default = the config's min(L, S), or a number")
    p.add_argument("--models", nargs="+", choices=("matcher", "loftr"), default=["matcher", "loftr"])
    p.add_argument("--no-stages", action="store_true", help="skip the per-stage timings")
    p.add_argument("--json", type=Path, default=None, help="write the results here as JSON")
    return p


def _write_json(path: Path, payload: dict) -> None:
    from onepose_jax.data.atomic import atomic_write_bytes

    atomic_write_bytes(path, json.dumps(payload, indent=1, default=float).encode())


def run(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    if args.reference_repo is not None and not (args.reference_repo / "src" / "models" / "OnePosePlus").is_dir():
        print(f"onepose bench: error: {args.reference_repo} is not a OnePose_Plus_Plus checkout "
              "(src/models/OnePosePlus is missing)", file=sys.stderr)
        return 1
    if "matcher" in args.models and args.reference_repo is None:
        print("onepose bench: error: the matcher benchmark needs --reference-repo (or pass --models loftr)",
              file=sys.stderr)
        return 1
    try:
        import kornia  # noqa: F401
        import torch  # noqa: F401
    except ImportError as err:
        print(f"onepose bench: error: the torch reference needs the parity extra (torch, kornia): {err}",
              file=sys.stderr)
        return 1
    from onepose_jax.eval.bench import pin_threads

    try:
        threads = pin_threads(args.threads)  # before jax starts its CPU backend
        from onepose_jax.eval.bench import BenchSettings, markdown_table, run_benchmarks

        settings = BenchSettings(repeats=args.repeats, warmup=args.warmup, points=tuple(args.points),
                                 thresholds=tuple(args.thresholds), dtype=args.dtype, precision=args.precision,
                                 max_matches=args.max_matches, models=tuple(args.models),
                                 stages=not args.no_stages)
    except ValueError as err:
        print(f"onepose bench: error: {err}", file=sys.stderr)
        return 1
    print(f"[bench] CPUs {threads['cpus']}, torch threads {threads.get('torch_threads')}, "
          f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}", flush=True)
    out = run_benchmarks(settings, args.reference_repo, log=lambda s: print(s, flush=True))
    out["threads"] = threads
    out["command"] = shlex.join(["onepose", "bench", *argv])
    print(markdown_table(out))
    if args.json is not None:
        _write_json(args.json, out)
        print(f"wrote {args.json}")
    return 0
