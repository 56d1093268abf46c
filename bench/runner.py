"""Side-by-side speed benchmark of our jitted networks against the torch reference (docs/architecture.md; docs/benchmarks.md).

Both sides run in one process with the same weights (a random torch init with re-drawn norm statistics, mapped
to our params by `nets.convert`), the same inputs and the same number of CPU threads, interleaved run by run so
that load from other processes hits both alike. Per case: compile time (lower + compile), steady-state median
of N runs after warm-up (`block_until_ready`), the torch median, the ratio, GFLOP/s against XLA's cost
analysis and an analytic matmul/conv count (`bench.flops`), stage times of both sides, and the agreement
of the outputs (conf matrix, match set, keypoints), so the timing is of equal work.

Our matchers have a static number of match slots K (docs/architecture.md, convention 2) and run the fine stage on all K; the
reference runs it on its M matches. `max_matches="auto"` sizes K to the point bucket of the reference's M
(equal work); None keeps the config's default K = min(L, S).
"""

from __future__ import annotations

import dataclasses
import os
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from onepose_jax.bench import flops as bench_flops
from onepose_jax.bench.cases import Case, loftr_case, matcher_case


@dataclass(frozen=True)
class BenchSettings:
    """What to run: repeats after `warmup` runs per side, 3D point counts of the matcher cases, thresholds (the
    config's and 0, which selects every mutual nearest neighbour so the fine stage works), compute dtype and
    matmul precision of our side, `max_matches` ("auto" | None | int) and which models."""

    repeats: int = 5
    warmup: int = 1
    points: tuple[int, ...] = (2000, 15000)
    thresholds: tuple[str, ...] = ("config", "0")
    dtype: str = "float32"
    precision: str = "default"
    max_matches: Any = "auto"
    models: tuple[str, ...] = ("matcher", "loftr")
    image_hw_matcher: tuple[int, int] = (512, 512)
    image_hw_loftr: tuple[int, int] = (480, 640)
    stages: bool = True
    seed: int = 0

    def __post_init__(self):
        if self.repeats < 1 or self.warmup < 0:
            raise ValueError(f"repeats must be >= 1 and warmup >= 0, got {self.repeats}, {self.warmup}")
        if self.dtype not in ("float32", "bfloat16"):
            raise ValueError(f"dtype must be float32 or bfloat16, got {self.dtype!r}")
        bad = [m for m in self.models if m not in ("matcher", "loftr")]
        if bad:
            raise ValueError(f"models may only hold 'matcher' and 'loftr', got {bad}")
        if any(p <= 0 for p in self.points):
            raise ValueError(f"point counts must be positive, got {self.points}")


def require_torch() -> None:
    """ValueError (one line: an installation to fix, not a bug) where torch or kornia, the reference's side of
    every benchmark, is not installed."""
    try:
        import kornia  # noqa: F401
        import torch  # noqa: F401
    except ImportError as err:
        raise ValueError(f"the torch reference needs the parity extra (pip install -e '.[parity]'): {err}") from None


def pin_threads(n: int | None) -> dict[str, Any]:
    """Restrict this process to `n` CPUs (affinity) and torch to `n` threads; call before jax starts its backend.

    XLA's CPU client sizes its intra-op (Eigen) thread pool from the process's CPU affinity when the backend
    starts, so pinning the affinity first gives both sides the same cores. Returns what was set.
    """
    cpus = sorted(os.sched_getaffinity(0))
    if n is not None:
        if not 1 <= n <= len(cpus):
            raise ValueError(f"--threads must be in [1, {len(cpus)}] (CPUs available to this process), got {n}")
        cpus = cpus[:n]
        os.sched_setaffinity(0, cpus)
    info = {"cpus": cpus, "threads": len(cpus)}
    try:
        import torch
    except ImportError:
        return info
    torch.set_num_threads(len(cpus))
    info["torch_threads"] = torch.get_num_threads()
    return info


def _stats(runs: list[float], cpu: list[float]) -> dict[str, Any]:
    return {"median": statistics.median(runs), "min": min(runs), "max": max(runs), "runs": runs,
            "cpu_median": statistics.median(cpu), "cpu_runs": cpu}


def time_interleaved(fns: dict[str, Callable[[], Any]], repeats: int, warmup: int) -> dict[str, dict]:
    """Run every fn once per round, `warmup` rounds untimed then `repeats` timed; returns stats per name.

    Besides wall time, the process CPU time of each run (all threads: core-seconds, spin-waits included) is
    recorded: on a shared machine it shows the work done where wall time also shows the waiting for a core.
    """
    runs = {name: [] for name in fns}
    cpu = {name: [] for name in fns}
    for r in range(warmup + repeats):
        for name, fn in fns.items():
            t0, c0 = time.perf_counter(), time.process_time()
            fn()
            dt, dc = time.perf_counter() - t0, time.process_time() - c0
            if r >= warmup:
                runs[name].append(dt)
                cpu[name].append(dc)
    return {name: _stats(runs[name], cpu[name]) for name in fns}


@dataclass
class CaseResult:
    """One benchmarked case (see the module docstring); times in seconds, FLOPs per forward."""

    name: str
    info: dict
    compile_s: float
    ours: dict
    torch: dict
    ratio: float
    flops: dict
    agreement: dict
    stages: dict = field(default_factory=dict)


def _gflops(flops: float | None, seconds: float) -> float | None:
    return None if flops is None or seconds <= 0 else flops / seconds / 1e9


def run_case(case: Case, settings: BenchSettings) -> CaseResult:
    """Compile, check agreement, time both sides interleaved and (optionally) stage by stage.

    Each side runs once untimed first (the reference's match count sizes K; the agreement check), then
    `settings.warmup` untimed and `settings.repeats` timed rounds.
    """
    ref = case.torch_forward()
    case.compile(ref)
    agreement = case.compare(ref)
    timed = time_interleaved({"torch": case.torch_forward, "ours": case.ours_forward}, settings.repeats,
                             settings.warmup)
    t_ours, t_torch = timed["ours"]["median"], timed["torch"]["median"]
    flops = dict(case.flops())
    flops["gflops_per_s_ours_xla"] = _gflops(flops.get("xla"), t_ours)
    flops["gflops_per_s_ours_analytic"] = _gflops(flops.get("analytic_ours"), t_ours)
    flops["gflops_per_s_torch_analytic"] = _gflops(flops.get("analytic_torch"), t_torch)
    stages = case.stage_times(settings.repeats, settings.warmup) if settings.stages else {}
    return CaseResult(case.name, case.info, case.compile_s, timed["ours"], timed["torch"], t_ours / t_torch,
                      flops, agreement, stages)


def build_cases(settings: BenchSettings, reference_repo) -> list[Callable[[], Case]]:
    """Deferred case constructors in run order (each builds its models when called)."""
    cases = []
    kw = dict(dtype=settings.dtype, precision=settings.precision, max_matches=settings.max_matches,
              seed=settings.seed)
    if "matcher" in settings.models:
        if reference_repo is None:
            raise ValueError("the matcher benchmark needs --reference-repo (a zju3dv/OnePose_Plus_Plus checkout)")
        for n in settings.points:
            for thr in settings.thresholds:
                cases.append(lambda n=n, thr=thr: matcher_case(reference_repo, n, thr, settings.image_hw_matcher, **kw))
    if "loftr" in settings.models:
        for thr in settings.thresholds:
            cases.append(lambda thr=thr: loftr_case(thr, settings.image_hw_loftr, **kw))
    return cases


def run_benchmarks(settings: BenchSettings, reference_repo=None, log: Callable[[str], None] = print) -> dict:
    """Run every case of `settings`; returns a JSON-ready dict (machine, versions, settings, results)."""
    machine = bench_flops.machine_info()
    out = {"date": time.strftime("%Y-%m-%d %H:%M:%S %Z"), "machine": machine, "versions": versions(),
           "settings": dataclasses.asdict(settings), "results": []}
    for make in build_cases(settings, reference_repo):
        case = make()
        log(f"[bench] {case.name} ...")
        res = run_case(case, settings)
        out["results"].append(dataclasses.asdict(res))
        log(format_result(res, machine))
        del case
    return out


def versions() -> dict[str, str]:
    """Versions of the libraries that matter for the timings."""
    import jax
    import jaxlib

    got = {"jax": jax.__version__, "jaxlib": jaxlib.__version__, "xla_flags": os.environ.get("XLA_FLAGS", "")}
    try:
        import torch

        got["torch"] = torch.__version__
        info = torch.__config__.parallel_info().splitlines()
        got["torch_parallel"] = "; ".join(x.strip() for x in info if "OpenMP" in x or "MKL" in x)
    except ImportError:
        pass
    try:
        import kornia

        got["kornia"] = kornia.__version__
    except ImportError:
        pass
    return got


def format_result(res: CaseResult, machine: dict | None = None) -> str:
    """A few human-readable lines for one case."""
    o, t, f, a = res.ours, res.torch, res.flops, res.agreement
    g = lambda x: "n/a" if x is None else f"{x:.0f}"  # noqa: E731
    lines = [
        f"{res.name}: ours {o['median']:.3f} s [{o['min']:.3f}-{o['max']:.3f}]  torch {t['median']:.3f} s "
        f"[{t['min']:.3f}-{t['max']:.3f}]  ratio {res.ratio:.2f}  compile {res.compile_s:.1f} s  "
        f"(CPU s: ours {o['cpu_median']:.2f}, torch {t['cpu_median']:.2f}, ratio {o['cpu_median'] / t['cpu_median']:.2f})",
        f"  GFLOP/s ours {g(f.get('gflops_per_s_ours_analytic'))} (analytic {f.get('analytic_ours', 0) / 1e9:.1f} "
        f"GFLOP; XLA {g(f.get('gflops_per_s_ours_xla'))} of {(f.get('xla') or 0) / 1e9:.1f}), torch "
        f"{g(f.get('gflops_per_s_torch_analytic'))}" + (f", peak est. {machine['peak_gflops_fp32']:.0f}" if machine else ""),
        "  agreement: " + ", ".join(f"{k} {v}" for k, v in a.items()),
    ]
    for side in ("ours", "torch"):
        if res.stages.get(side):
            lines.append(f"  stages {side}: " + ", ".join(f"{k} {v:.3f}" for k, v in res.stages[side].items()))
    return "\n".join(lines)


def markdown_table(out: dict) -> str:
    """The results of `run_benchmarks` as a markdown table (times in seconds, medians)."""
    peak = out["machine"]["peak_gflops_fp32"]
    rows = ["| case | ours (s) | torch (s) | ours/torch | CPU-time ratio | compile (s) | K | matches (torch/ours) | "
            "conf max diff | GFLOP (analytic) | ours GFLOP/s | % of peak |", "|" + " --- |" * 12]
    for r in out["results"]:
        o, t, f, a = r["ours"], r["torch"], r["flops"], r["agreement"]
        gps = f.get("gflops_per_s_ours_analytic") or 0.0
        rows.append(
            f"| {r['name']} | {o['median']:.3f} ({o['min']:.2f}-{o['max']:.2f}) | {t['median']:.3f} "
            f"({t['min']:.2f}-{t['max']:.2f}) | {r['ratio']:.2f} | {o['cpu_median'] / t['cpu_median']:.2f} | "
            f"{r['compile_s']:.1f} | {a['slots_K']} | "
            f"{a['matches_torch']}/{a['matches_ours']}"
            f"{'' if a['same_match_set'] else ' (' + str(a.get('matches_common')) + ' common)'} | "
            f"{a['conf_max_abs_diff']:.1e} | {f['analytic_ours'] / 1e9:.1f} | {gps:.0f} | {100 * gps / peak:.0f} |")
    return "\n".join(rows)
