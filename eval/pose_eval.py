"""Pose evaluation: estimation records scored against true poses, and the pipelines behind `onepose estimate`,
`onepose demo` (one object) and `onepose evaluate-poses` (the bundled validation objects, or any rendered or
captured objects).

The steps are apart: `pose.estimate` yields `FrameRecord`s; `pose.estimate.write_estimates` writes them;
`score_records` turns them into `eval.report.FrameResult`s against a sequence's true poses; `draw_results`
draws the box pictures and success curves. `estimate_methods` runs the four for every method on every query
sequence (the pipeline of `estimate`); `run_pose_eval` reconstructs each object first (the pipeline of `demo`
and `evaluate-poses`):

For each object folder (OnePose layout): `sfm.reconstruct` of its reference (first) sequence into
`<out>/models/<object>` (resumable: a finished model is reused; the SfM is deterministic), then
`estimate_methods` on its test (last) sequence with the OnePose++ matcher against that model and, with `sift`,
the SIFT baseline (`eval.sift`) against a SIFT SfM of the same reference images, into `<out>/estimate/<object>/`.
The frames of all objects are then scored together per method: `<out>/<method>/results.json|csv` and
`summary.txt` (per object, the mean over objects, pooled), and `<out>/cm_degree_curve.png` (each method's
k cm - k deg success, mean over objects).

Results are keyed by object and sequence (the sequence folder and its parent, the object folder); two query
sequences with the same key in one call are refused.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from onepose_jax.pose.estimate import (
    EstimateConfig,
    FrameRecord,
    estimate_sequence,
    estimate_sequence_detect,
    write_estimates,
)
from onepose_jax.pose.matchers import Matcher2D3D, PerImage

#: k of the k cm - k deg success-rate curves (`estimate_methods`' cm_degree_curve.png)
CURVE_KS = np.arange(1.0, 11.0)


def score_records(records: Sequence[FrameRecord], seq_dir: str | Path, object_name: str | None = None) -> list:
    """`eval.report.FrameResult`s of a sequence's records against its true poses (`poses_ba/`), with ADD(-S)
    (`model.ply` and `diameter.txt` of the object folder) and Proj2D (the sequence's `intrin/`) where present."""
    from onepose_jax.data.onepose import read_sequence
    from onepose_jax.eval.report import evaluate_frame

    seq_dir = Path(seq_dir)
    seq = read_sequence(seq_dir)
    obj_dir = seq_dir.parent
    points = None
    if (obj_dir / "model.ply").is_file():  # ADD over the mesh's vertices, as the reference's model_eval.ply
        import trimesh

        points = np.asarray(trimesh.load(str(obj_dir / "model.ply"), force="mesh", process=False).vertices, np.float64)
    diameter = float((obj_dir / "diameter.txt").read_text().split()[0]) if (obj_dir / "diameter.txt").is_file() \
        else None
    index = {n: i for i, n in enumerate(seq.names)}
    out = []
    for r in records:
        i = index[r.frame]
        out.append(evaluate_frame(object_name or obj_dir.name, seq_dir.name, r.frame, seq.T_cam_obj[i], r.T_cam_obj,
                                  failure=None if r.ok else r.status,
                                  model_points=points if diameter is not None else None, diameter_m=diameter,
                                  K_full=None if seq.K_full is None else seq.K_full[i], timings=r.seconds))
    return out




def sequence_keys(sequences: Sequence[str | Path]) -> dict[tuple[str, str], Path]:
    """(object, sequence) -> sequence folder; ValueError where two folders share a key (they would overwrite
    each other's estimates and be scored as one)."""
    keys: dict[tuple[str, str], Path] = {}
    for s in sequences:
        s = Path(s)
        key = (s.absolute().parent.name, s.absolute().name)
        if key in keys:
            same = keys[key].resolve() == s.resolve()
            raise ValueError(f"{s}: {'named twice' if same else f'the same object/sequence name as {keys[key]}'} "
                             f"({key[0]}/{key[1]}); give each query sequence once, from object folders of "
                             "distinct names")
        keys[key] = s
    return keys


def draw_results(folder: Path, frames: list, sequences: dict[tuple[str, str], Path]) -> None:
    """`folder/pictures/<object>__<sequence>.png`: evenly spaced frames with the true box in green and the
    estimate in blue, on the sequences' `color/` crops (`eval.pictures.write_summary_sheets`)."""
    import cv2
    from onepose_jax.data.onepose import read_sequence
    from onepose_jax.eval import pictures as P
    from onepose_jax.pose.detect import read_corners

    read = functools.cache(read_sequence)

    def crop(fr):
        seq = read(sequences[(fr.object, fr.sequence)])
        i = seq.names.index(fr.frame)
        return cv2.cvtColor(cv2.imread(str(seq.image_paths[i])), cv2.COLOR_BGR2RGB), seq.K_crop[i]

    def corners(obj: str) -> np.ndarray:
        return read_corners(next(p.parent for (o, _), p in sequences.items() if o == obj))

    P.write_summary_sheets(folder / "pictures", frames, load_image=lambda fr: crop(fr)[0],
                           intrinsics=lambda fr: crop(fr)[1], corners=corners)


def estimate_methods(methods: dict[str, Matcher2D3D | PerImage], sequences: list[Path], out: str | Path,
                     config: EstimateConfig | None = None, *, pictures: bool = True, detector=None,
                     log=None, lifters: dict[str, Any] | None = None) -> dict[str, Any]:
    """Every method (name -> `pose.matchers.Matcher2D3D`) on every query sequence, written and scored the same
    way.

    Per method (in `out/<method>/` when there are several, else in `out/`): `write_estimates` per sequence,
    results.json / results.csv / summary.txt (`eval.report.write_report`) and, with `pictures`, the box
    pictures (`draw_results`). With `pictures`, also `out/cm_degree_curve.png`: each method's k cm - k deg
    success rate (mean over objects) against k. With `config.crop == "detect"`, `detector` (a
    `pose.detect.Detector` of the model's reference views) finds the object in each sequence's full frames. A
    sequence without true poses (no `poses_ba/`) gets its estimates written but is not scored. lifters: method ->
    its `pose.lifted.LoftrLifter` (where `config.matches` asks for LoFTR's lifted matches). Returns
    {method: (eval.report.Summary, its scored eval.report.FrameResults)} (methods with no scored frame are
    left out).
    """
    from onepose_jax.eval import pictures as P
    from onepose_jax.eval.report import write_report
    from onepose_jax.pose.detect import read_corners

    config = EstimateConfig() if config is None else config
    out = Path(out)
    log = log or (lambda line: print(line, flush=True))
    seqs = sequence_keys(sequences)
    if config.crop == "detect" and detector is None:
        raise ValueError("crop 'detect' needs a detector (pose.detect.Detector)")
    summaries, curves = {}, {}
    for method, match in methods.items():
        folder = out / method if len(methods) > 1 else out
        frames = []
        solved = total = 0
        for s in seqs.values():
            lifter = (lifters or {}).get(method)
            if config.crop == "detect":
                records = estimate_sequence_detect(match, s, detector, read_corners(s.parent), config, lifter=lifter)
            else:
                records = estimate_sequence(match, s, config, lifter=lifter)
            write_estimates(folder, s.name, records)
            solved += sum(r.T_cam_obj is not None for r in records)
            total += len(records)
            if (s / "poses_ba").is_dir():
                frames += score_records(records, s)
        log(f"{method}: {solved} of {total} frames solved")
        if not frames:
            continue
        summaries[method] = (write_report(folder, frames), frames)
        if pictures:
            draw_results(folder, frames, seqs)
            curves[method] = (CURVE_KS, P.cm_degree_curve(frames, CURVE_KS))
    if pictures and curves:
        P.plot_success_curves(out / "cm_degree_curve.png", curves, "k (cm, deg)",
                              title="k cm - k deg success (mean over objects)")
    return summaries


@dataclass
class PoseEval:
    """summaries: method -> `eval.report.Summary` over every object; points: object -> model points;
    seconds: object -> {"reconstruct", "estimate"}; out: the output folder; analysis: object -> the summary of
    `eval.pose_analysis` (with `analyse`)."""

    summaries: dict[str, Any]
    points: dict[str, int] = field(default_factory=dict)
    seconds: dict[str, dict[str, float]] = field(default_factory=dict)
    out: Path = Path(".")
    analysis: dict[str, dict[str, Any]] = field(default_factory=dict)


def run_pose_eval(captures: Sequence[str | Path], out: str | Path, matcher, loftr, *,
                  config: EstimateConfig | None = None, side: int | None = None, sift: bool = True,
                  detector_config=None, force: bool = False, progress: bool = True,
                  log: Callable[[str], None] | None = None, select=None, analyse: bool = False,
                  lift=None, thr: float | None = None) -> PoseEval:
    """The pipeline of the module docstring. config: the estimation settings (default `EstimateConfig()`; its
    side, where set, must equal the models'); side: the side each object is reconstructed at (None:
    `config.side`, else the side `matcher` was trained at, `nets.pretrained.trained_side`); matcher: a
    `nets.matcher.OnePosePlusMatcher`, loftr: the `nets.loftr.LoFTR` of the SfM (and of the detector with
    `config.crop == "detect"`, `detector_config` a `pose.detect.DetectConfig`). `force` redoes every
    reconstruction; select: which of our matcher's matches go on to PnP (a `pose.matchers.MatchSelection`,
    default all); analyse: also run `eval.pose_analysis` on each test sequence (gt-box crops) into
    `<out>/analysis.json` and `<out>/analysis.md`; lift: the `pose.lifted.LiftConfig` of LoFTR's lifted matches
    (where `config.matches` asks for them); thr: the matcher's coarse threshold (None: its config's)."""
    from onepose_jax.data.onepose import read_object
    from onepose_jax.eval import pictures as P
    from onepose_jax.eval.report import write_report
    from onepose_jax.eval.sift import sift_baseline
    from onepose_jax.nets.pretrained import trained_side
    from onepose_jax.pose.matchers import matcher_2d3d
    from onepose_jax.sfm.reconstruct import ReconstructConfig, reconstruct

    if not captures:
        raise ValueError("run_pose_eval needs at least one object folder")
    config = EstimateConfig() if config is None else config
    side = side or config.side or trained_side(matcher)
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
                                    ReconstructConfig(sequences=(0,), down_ratio=1, side=side),
                                    force=force, progress=progress)
        t_sfm = time.perf_counter() - t0
        log(f"{cap.name}: object model of {report['frames']} reference views at {model.side} px, "
            f"{model.num_points} points ({t_sfm:.1f} s)")
        methods: dict[str, Matcher2D3D] = {"ours": matcher_2d3d(matcher, model, thr, max_batch=config.batch,
                                                                select=select)}
        if sift:
            methods["sift"] = sift_baseline(model, out / "estimate" / cap.name / "sift_sfm")
        detector = None
        if config.crop == "detect":
            from onepose_jax.pose.detect import DetectConfig, Detector, reference_views

            dcfg = detector_config or DetectConfig()
            detector = Detector(loftr, reference_views(model, dcfg.references), dcfg)
        lifters = {}
        if config.matches != "matcher":
            from onepose_jax.pose.lifted import LiftConfig, LoftrLifter

            lifters["ours"] = LoftrLifter(loftr, model, lift or LiftConfig())
        t0 = time.perf_counter()
        scored = estimate_methods(methods, [seqs[-1]], out / "estimate" / cap.name, config, detector=detector,
                                  log=lambda line, name=cap.name: log(f"{name}: {line}"), lifters=lifters)
        result.seconds[cap.name] = {"reconstruct": t_sfm, "estimate": time.perf_counter() - t0}
        result.points[cap.name] = model.num_points
        if analyse:
            from onepose_jax.eval.pose_analysis import analyse_sequence, summarize_analysis
            from onepose_jax.pose.matchers import MatchSelection

            at_coarse = dataclasses.replace(select or MatchSelection(), keypoints="coarse")
            # the 2D-3D matcher's own matches (LoFTR's lifted ones are not analysed)
            rows = analyse_sequence(methods["ours"], seqs[-1],
                                    dataclasses.replace(config, crop="gt-box", matches="matcher"),
                                    coarse=matcher_2d3d(matcher, model, thr, max_batch=config.batch,
                                                        select=at_coarse))
            result.analysis[cap.name] = {**summarize_analysis(rows), "per_frame": rows}
        for method, (_, frs) in scored.items():
            frames.setdefault(method, []).extend(frs)
    curves = {}
    for method, frs in frames.items():
        result.summaries[method] = write_report(out / method, frs)
        curves[method] = (CURVE_KS, P.cm_degree_curve(frs, CURVE_KS))
    P.plot_success_curves(out / "cm_degree_curve.png", curves, "k (cm, deg)",
                          title="k cm - k deg success (mean over objects)")
    if analyse:
        import json

        from onepose_jax.eval.pose_analysis import analysis_table
        from onepose_jax.ops.files import atomic_write_text

        atomic_write_text(out / "analysis.json", json.dumps(result.analysis, indent=1) + "\n")
        atomic_write_text(out / "analysis.md", analysis_table(result.analysis) + "\n")
    return result
