"""2D-3D match quality: how many of a matcher's query-to-point matches are right under the true pose.

A 2D-3D matcher takes one query view and returns matches between object-model points and query pixels
(`Matcher2D3D`: image [H, W] -> (points [k, 3] object frame, pixels [k, 2] OpenCV centres)). A match is
correct when its point, projected with the view's true pose and intrinsics, lands within `px` pixels of the
matched pixel; a point at or behind the camera is a wrong match. Per frame and over a set of frames:
precision = correct / matches, matches per frame and correct matches per frame (the figure that rewards both).

The held-out protocol (`heldout_queries`): evenly spaced frames of a capture's test (last) sequence, as the
object-centric crops of `color/` (the reference's GT-box crops, SPEC 4) resized to the network's side.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from jaxtyping import Float
from onepose_jax.ops.geometry import reprojection_errors
from onepose_jax.pose.matchers import Matcher2D3D, PerImage, matcher_2d3d, resolve_side


@dataclass(frozen=True, eq=False)
class Query2D3D:
    """One query view with its ground truth: image [H, W] float32 in [0, 1], K [3, 3] of that image,
    T_cam_obj [4, 4] the true pose; name identifies the frame in reports."""

    image: Float[np.ndarray, "H W"]
    K: Float[np.ndarray, "3 3"]
    T_cam_obj: Float[np.ndarray, "4 4"]
    name: str = ""




#: pixel radii of the error breakdown: 8 px is one coarse cell of the matcher (its coarse stage picked the
#: point's cell or a neighbour), 1 and 3 px are the fine stage's accuracy
WITHIN_PX = (1.0, 3.0, 8.0)


def match_quality_2d3d(match: Matcher2D3D | PerImage, queries: Sequence[Query2D3D], px: float = 3.0) -> dict[str, Any]:
    """Run `match` on every query; returns {"per_frame": [{name, matches, correct, precision, seconds, within}],
    "summary": {frames, matches, correct, precision (over all matches; 0 without any), matches_per_frame,
    correct_per_frame, seconds_per_frame, within}}. `within` breaks the errors down: per frame the number of
    matches within each radius of `WITHIN_PX` ({"1": n, "3": n, "8": n}), in the summary their share of all
    matches."""
    if not queries:
        raise ValueError("match_quality_2d3d needs at least one query view")
    rows = []
    for q in queries:
        t0 = time.perf_counter()
        pts, pix = match(q.image)
        seconds = time.perf_counter() - t0
        err = reprojection_errors(pts, pix, q.K, q.T_cam_obj)
        n, c = int(len(err)), int(np.sum(err < px))
        rows.append({"name": q.name, "matches": n, "correct": c, "precision": c / n if n else 0.0,
                     "seconds": seconds, "within": {f"{t:g}": int(np.sum(err < t)) for t in WITHIN_PX}})
    n = sum(r["matches"] for r in rows)
    c = sum(r["correct"] for r in rows)
    summary = {"frames": len(rows), "matches": n, "correct": c, "precision": c / n if n else 0.0,
               "matches_per_frame": n / len(rows), "correct_per_frame": c / len(rows),
               "seconds_per_frame": float(np.mean([r["seconds"] for r in rows])), "within": _within_share(rows)}
    return {"per_frame": rows, "summary": summary}


def _within_share(rows: list[dict]) -> dict[str, float]:
    """Share of all matches of `rows` within each radius of their `within` counts (0 without matches)."""
    n = sum(r["matches"] for r in rows)
    return {t: sum(r["within"][t] for r in rows) / n if n else 0.0 for t in rows[0]["within"]}


def heldout_queries(capture_dir: str | Path, n: int, side: int, sequence: int = -1) -> list[Query2D3D]:
    """`n` evenly spaced frames (all when fewer) of sequence `sequence` (default the last: the test sequence of
    a rendered capture) of a rendered object folder, as [side, side] object-centric crops with their K and
    true pose (`data.views.RenderedViews.view`)."""
    from onepose_jax.data.onepose import read_object
    from onepose_jax.data.views import RenderedViews

    if n < 1:
        raise ValueError(f"heldout_queries needs n >= 1 frames, got {n}")
    views = RenderedViews(read_object(capture_dir).sequence_dirs)
    s = range(len(views.sequences))[sequence]
    seq = views.sequences[s]
    frames = np.unique(np.linspace(0, len(seq) - 1, min(n, len(seq))).round().astype(int))
    out = []
    for i in frames.tolist():
        v = views.view(s, i, side)
        out.append(Query2D3D(v["image"].astype(np.float32), v["K"], v["T_cam_obj"],
                             f"{Path(capture_dir).name}/{seq.path.name}/{seq.names[i]}"))
    return out


def _summed(rows: list[dict]) -> dict[str, float]:
    n, c = sum(r["matches"] for r in rows), sum(r["correct"] for r in rows)
    return {"frames": len(rows), "precision": c / n if n else 0.0, "matches_per_frame": n / len(rows),
            "correct_per_frame": c / len(rows), "within": _within_share(rows)}


def evaluate_objects(captures: Sequence[str | Path], models: Sequence[str | Path], matcher, work: str | Path, *,
                     side: int | None = None, frames: int = 16, px: float = 3.0, thr: float | None = None,
                     sift: bool = True) -> dict[str, Any]:
    """2D-3D match quality on held-out rendered objects: for each capture, `frames` frames of its test (last)
    sequence at its model's side (`side`, where given, must equal it: `pose.matchers.resolve_side`), matched by `matcher` (a `nets.matcher.OnePosePlusMatcher`) against its object model
    (`models[o]`, a saved `sfm.ObjectModel` folder) and, with `sift`, by the SIFT baseline against a SIFT SfM of
    the same reference sequence (the first; same known poses, same filters) on the same frames. Returns
    {"per_frame": {method: rows}, "objects": {method: {object: figures}}, "classes": {method: {class: figures}},
    "sift_points": {object: n}}; work holds the SIFT SfM's COLMAP files."""
    from onepose_jax.eval.match_quality import texture_classes
    from onepose_jax.eval.sift import sift_matcher_2d3d, sift_sfm
    from onepose_jax.sfm.object_model import ObjectModel
    from onepose_jax.sfm.reconstruct import ReconstructConfig

    if len(models) != len(captures):
        raise ValueError(f"{len(models)} object models for {len(captures)} captures: give one per capture")
    classes = texture_classes(captures)
    per_frame: dict[str, list] = {"ours": []}
    if sift:
        per_frame["sift"] = []
    sift_points = {}
    for cap, model_dir in zip(captures, models, strict=True):
        name = Path(cap).name
        model = ObjectModel.load(model_dir)
        at = resolve_side(model.side, side)
        queries = heldout_queries(cap, frames, at)
        methods = {"ours": matcher_2d3d(matcher, model, thr)}
        if sift:
            sfm = sift_sfm(cap, Path(work) / name, ReconstructConfig(sequences=(0,), down_ratio=1, side=at))
            sift_points[name] = int(len(sfm["points"]))
            methods["sift"] = sift_matcher_2d3d(sfm["points"], sfm["descriptors"])
        for method, match in methods.items():
            rows = match_quality_2d3d(match, queries, px)["per_frame"]
            per_frame[method] += [{**r, "object": name, "class": classes[name]} for r in rows]
    out: dict[str, Any] = {"per_frame": per_frame, "objects": {}, "classes": {}, "sift_points": sift_points,
                           "px": px}
    for method, rows in per_frame.items():
        for key, field in (("objects", "object"), ("classes", "class")):
            groups: dict[str, list] = {}
            for r in rows:
                groups.setdefault(r[field], []).append(r)
            out[key][method] = {g: _summed(v) for g, v in sorted(groups.items())}
    return out


def table(results: dict[str, Any]) -> str:
    """Markdown table of `evaluate_objects`' figures: per object, then per texture class, each method a row;
    the last column is the error breakdown (`WITHIN_PX`: share of the matches within 1 / 3 / 8 px)."""
    radii = " / ".join(f"{t:g}" for t in WITHIN_PX)
    lines = [f"| object | method | precision@{results.get('px', 3.0):g}px | matches / frame | correct / frame | "
             f"within {radii} px |", "| --- | --- | --- | --- | --- | --- |"]
    for key in ("objects", "classes"):
        names = sorted(next(iter(results[key].values())))
        for name in names:
            for method, groups in results[key].items():
                f = groups[name]
                label = name if key == "objects" else f"**{name}**"
                within = " / ".join(f"{v:.2f}" for v in f["within"].values()) if f["matches_per_frame"] else "-"
                lines.append(f"| {label} | {method} | {f['precision']:.3f} | {f['matches_per_frame']:.1f} | "
                             f"{f['correct_per_frame']:.1f} | {within} |")
    return "\n".join(lines)
