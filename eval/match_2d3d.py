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
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from jaxtyping import Float
from onepose_jax.ops.geometry import project, transform_points


@dataclass(frozen=True, eq=False)
class Query2D3D:
    """One query view with its ground truth: image [H, W] float32 in [0, 1], K [3, 3] of that image,
    T_cam_obj [4, 4] the true pose; name identifies the frame in reports."""

    image: Float[np.ndarray, "H W"]
    K: Float[np.ndarray, "3 3"]
    T_cam_obj: Float[np.ndarray, "4 4"]
    name: str = ""


#: image [H, W] -> (matched object points [k, 3], matched query pixels [k, 2])
Matcher2D3D = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


def reprojection_errors(points_obj: Float[np.ndarray, "k 3"], pixels: Float[np.ndarray, "k 2"],
                        K: Float[np.ndarray, "3 3"], T_cam_obj: Float[np.ndarray, "4 4"]) -> Float[np.ndarray, " k"]:
    """Pixel distance `[k]` between each point's projection under the true pose and its matched pixel;
    infinite for a point at or behind the camera."""
    points_obj = np.asarray(points_obj, np.float64).reshape(-1, 3)
    pixels = np.asarray(pixels, np.float64).reshape(-1, 2)
    if len(points_obj) != len(pixels):
        raise ValueError(f"{len(points_obj)} matched points but {len(pixels)} matched pixels")
    uv, z = project(np.asarray(K, np.float64), transform_points(np.asarray(T_cam_obj, np.float64), points_obj))
    err = np.linalg.norm(uv - pixels, axis=-1)
    return np.where(z > 0, err, np.inf)


#: pixel radii of the error breakdown: 8 px is one coarse cell of the matcher (its coarse stage picked the
#: point's cell or a neighbour), 1 and 3 px are the fine stage's accuracy
WITHIN_PX = (1.0, 3.0, 8.0)


def match_quality_2d3d(match: Matcher2D3D, queries: Sequence[Query2D3D], px: float = 3.0) -> dict[str, Any]:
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


def heldout_queries(capture_dir: str | Path, n: int, size: int, sequence: int = -1) -> list[Query2D3D]:
    """`n` evenly spaced frames (all when fewer) of sequence `sequence` (default the last: the test sequence of
    a rendered capture) of a rendered object folder, as [size, size] object-centric crops with their K and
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
        v = views.view(s, i, size)
        out.append(Query2D3D(v["image"].astype(np.float32), v["K"], v["T_cam_obj"],
                             f"{Path(capture_dir).name}/{seq.path.name}/{seq.names[i]}"))
    return out


def _matcher_forward(m, image, kp, dc, df, valid, thr):
    out = m(image, kp, dc, df, valid, thr=thr, conf_matrix=False)  # inference: no matrix out
    return out.mkpts_3d, out.mkpts_query_f, out.valid


def batch_bucket(n: int, max_batch: int) -> int:
    """Smallest power of two >= n, capped at max_batch (a few compiled batch shapes for any sequence length)."""
    if n < 1 or max_batch < 1:
        raise ValueError(f"need n >= 1 and max_batch >= 1, got n={n}, max_batch={max_batch}")
    b = 1
    while b < n and b < max_batch:
        b *= 2
    return min(b, max_batch)


class NetMatcher2D3D:
    """A `nets.matcher.OnePosePlusMatcher` (eval mode) and an `sfm.ObjectModel` as a `Matcher2D3D`.

    The model's points are padded once (to `size`, default `nets.points.point_bucket`). `match(image)` runs one
    query; `match.batch(images)` runs up to `max_batch` queries per call through the same jitted forward, the
    batch padded to a power of two (`batch_bucket`) by repeating the last image, so a sequence of any length
    compiles at most log2(max_batch) + 1 programs. Each query's matches are those it gets alone (the network
    treats batch rows independently; tests/eval/test_estimate.py checks batched against single). thr: the
    coarse threshold (None = the network config's).
    """

    def __init__(self, matcher, model, thr: float | None = None, size: int | None = None, max_batch: int = 4):
        import jax.numpy as jnp
        from onepose_jax.nets.jitted import bind
        from onepose_jax.nets.points import pad_points

        if max_batch < 1:
            raise ValueError(f"max_batch must be >= 1, got {max_batch}")
        self.matcher, self.thr, self.max_batch = matcher, thr, int(max_batch)
        # jitted once per structure and input shape, shared by every model; the module graph walked once here
        self._forward = bind(_matcher_forward, matcher, ("thr",))
        self._points = [jnp.asarray(x)[None] for x in pad_points(model.points, model.desc_coarse,
                                                                   model.desc_fine, size)]

    def _run(self, images: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        import jax.numpy as jnp

        b = images.shape[0]
        args = [jnp.broadcast_to(x, (b,) + x.shape[1:]) for x in self._points]
        x = jnp.asarray(images, jnp.float32)[..., None]
        pts, pix, valid = (np.asarray(a) for a in self._forward(x, *args, thr=self.thr))
        return [(pts[i][valid[i]], pix[i][valid[i]]) for i in range(b)]

    @staticmethod
    def _check(images: np.ndarray) -> None:
        if images.ndim != 3 or images.shape[1] % 8 or images.shape[2] % 8:
            raise ValueError(f"the matcher needs grayscale images [B, H, W] with sides multiple of 8, "
                             f"got {images.shape}")

    def __call__(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        image = np.asarray(image)
        if image.ndim != 2:
            raise ValueError(f"the matcher needs one grayscale image [H, W], got {image.shape}")
        self._check(image[None])
        return self._run(image[None])[0]

    def batch(self, images: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """Matches of each of `images` [B, H, W] (any B >= 1), in `max_batch`-sized padded calls."""
        images = np.asarray(images)
        self._check(images)
        out: list[tuple[np.ndarray, np.ndarray]] = []
        for start in range(0, len(images), self.max_batch):
            chunk = images[start:start + self.max_batch]
            b = batch_bucket(len(chunk), self.max_batch)
            padded = np.concatenate([chunk, np.repeat(chunk[-1:], b - len(chunk), axis=0)])
            out += self._run(padded)[:len(chunk)]
        return out


def matcher_2d3d(matcher, model, thr: float | None = None, size: int | None = None,
                 max_batch: int = 4) -> NetMatcher2D3D:
    """`NetMatcher2D3D(matcher, model, thr, size, max_batch)`: the OnePose++ matcher as a `Matcher2D3D`."""
    return NetMatcher2D3D(matcher, model, thr, size, max_batch)


def sift_matcher_2d3d(points: Float[np.ndarray, "P 3"], descriptors: Float[np.ndarray, "P 128"],
                      ratio: float = 0.8, max_features: int = 4000) -> Matcher2D3D:
    """The keypoint baseline as a `Matcher2D3D`: the query's SIFT features matched to the points' mean SIFT
    descriptors (`eval.sfm_eval.sift_sfm`) by nearest neighbour under the ratio test (OnePose's 2D-3D
    matching without its learned attention)."""
    from onepose_jax.eval.sfm_eval import ratio_matches, sift_features

    points = np.asarray(points, np.float64).reshape(-1, 3)
    descriptors = np.asarray(descriptors, np.float32).reshape(-1, 128)
    if len(points) != len(descriptors):
        raise ValueError(f"{len(points)} points but {len(descriptors)} descriptors")

    def match(image: np.ndarray):
        kps, descs = sift_features(image[None], max_features)
        m = ratio_matches(descs[0], descriptors, ratio, mutual=False)
        return points[m[:, 1]], kps[0][m[:, 0]]

    return match


def _summed(rows: list[dict]) -> dict[str, float]:
    n, c = sum(r["matches"] for r in rows), sum(r["correct"] for r in rows)
    return {"frames": len(rows), "precision": c / n if n else 0.0, "matches_per_frame": n / len(rows),
            "correct_per_frame": c / len(rows), "within": _within_share(rows)}


def evaluate_objects(captures: Sequence[str | Path], models: Sequence[str | Path], matcher, work: str | Path, *,
                     size: int = 256, frames: int = 16, px: float = 3.0, thr: float | None = None,
                     sift: bool = True) -> dict[str, Any]:
    """2D-3D match quality on held-out rendered objects: for each capture, `frames` frames of its test (last)
    sequence at `size`, matched by `matcher` (a `nets.matcher.OnePosePlusMatcher`) against its object model
    (`models[o]`, a saved `sfm.ObjectModel` folder) and, with `sift`, by the SIFT baseline against a SIFT SfM of
    the same reference sequence (the first; same known poses, same filters) on the same frames. Returns
    {"per_frame": {method: rows}, "objects": {method: {object: figures}}, "classes": {method: {class: figures}},
    "sift_points": {object: n}}; work holds the SIFT SfM's COLMAP files."""
    from onepose_jax.eval.match_quality import texture_classes
    from onepose_jax.eval.sfm_eval import sift_sfm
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
        queries = heldout_queries(cap, frames, size)
        model = ObjectModel.load(model_dir)
        methods = {"ours": matcher_2d3d(matcher, model, thr)}
        if sift:
            sfm = sift_sfm(cap, Path(work) / name, ReconstructConfig(sequences=(0,), down_ratio=1, image_size=size))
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
