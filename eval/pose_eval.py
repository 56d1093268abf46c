"""Held-out pose evaluation end to end: the one pipeline of `onepose demo` (one object) and `onepose
evaluate-poses` (the bundled validation objects, or any rendered or captured objects).

For each object folder (OnePose layout): `sfm.reconstruct` of its reference (first) sequence into
`<out>/models/<object>` (resumable: a finished model is reused; the SfM is deterministic), then
`eval.estimate.estimate_methods` on its test (last) sequence with the OnePose++ matcher against that model and,
with `sift`, the SIFT baseline against a SIFT SfM of the same reference images, into
`<out>/estimate/<object>/`. The frames of all objects are then scored together per method:
`<out>/<method>/results.json|csv` and `summary.txt` (per object, the mean over objects, pooled), and
`<out>/cm_degree_curve.png` (each method's k cm - k deg success, mean over objects).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from onepose_jax.eval.estimate import CURVE_KS, EstimateConfig, estimate_methods, sift_baseline


@dataclass
class PoseEval:
    """summaries: method -> `eval.report.Summary` over every object; points: object -> model points;
    seconds: object -> {"reconstruct", "estimate"}; out: the output folder."""

    summaries: dict[str, Any]
    points: dict[str, int] = field(default_factory=dict)
    seconds: dict[str, dict[str, float]] = field(default_factory=dict)
    out: Path = Path(".")


def run_pose_eval(captures: Sequence[str | Path], out: str | Path, matcher, loftr, *,
                  config: EstimateConfig | None = None, sift: bool = True, detector_config=None,
                  force: bool = False, progress: bool = True,
                  log: Callable[[str], None] | None = None) -> PoseEval:
    """The pipeline of the module docstring (config: the estimation settings, default `EstimateConfig()`); matcher: a `nets.matcher.OnePosePlusMatcher`, loftr: the
    `nets.loftr.LoFTR` of the SfM (and of the detector with `config.crop == "detect"`,
    `detector_config` an `eval.detect.DetectConfig`). `force` redoes every reconstruction."""
    from onepose_jax.data.onepose import read_object
    from onepose_jax.eval import pictures as P
    from onepose_jax.eval.match_2d3d import matcher_2d3d
    from onepose_jax.eval.report import write_report
    from onepose_jax.sfm.reconstruct import ReconstructConfig, reconstruct

    if not captures:
        raise ValueError("run_pose_eval needs at least one object folder")
    config = EstimateConfig() if config is None else config
    log = log or (lambda line: print(line, flush=True))
    out = Path(out)
    result = PoseEval({}, out=out)
    frames: dict[str, list] = {}
    for cap in captures:
        cap = Path(cap)
        seqs = read_object(cap).sequence_dirs
        if len(seqs) < 2:
            raise ValueError(f"{cap}: needs a reference and a test sequence, has {len(seqs)}")
        t0 = time.perf_counter()
        model, report = reconstruct(cap, out / "models" / cap.name, loftr,
                                    ReconstructConfig(sequences=(0,), down_ratio=1, image_size=config.size),
                                    force=force, progress=progress)
        t_sfm = time.perf_counter() - t0
        log(f"{cap.name}: object model of {report['frames']} reference views, {model.num_points} points "
            f"({t_sfm:.1f} s)")
        methods = {"ours": matcher_2d3d(matcher, model, max_batch=config.batch)}
        if sift:
            methods["sift"] = sift_baseline(model, out / "estimate" / cap.name / "sift_sfm", config.size)
        detector = None
        if config.crop == "detect":
            from onepose_jax.eval.detect import DetectConfig, Detector, reference_views

            dcfg = detector_config or DetectConfig()
            detector = Detector(loftr, reference_views(model, dcfg.references), dcfg)
        t0 = time.perf_counter()
        scored = estimate_methods(methods, [seqs[-1]], out / "estimate" / cap.name, config, detector=detector,
                                  log=lambda line, name=cap.name: log(f"{name}: {line}"))
        result.seconds[cap.name] = {"reconstruct": t_sfm, "estimate": time.perf_counter() - t0}
        result.points[cap.name] = model.num_points
        for method, (_, frs) in scored.items():
            frames.setdefault(method, []).extend(frs)
    curves = {}
    for method, frs in frames.items():
        result.summaries[method] = write_report(out / method, frs)
        curves[method] = (CURVE_KS, P.cm_degree_curve(frs, CURVE_KS))
    P.plot_success_curves(out / "cm_degree_curve.png", curves, "k (cm, deg)",
                          title="k cm - k deg success (mean over objects)")
    return result
