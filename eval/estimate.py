"""Object pose estimation (SPEC 4): each query frame matched to an object model, the reference's PnP-RANSAC,
and an optional refinement of the pose on the inliers.

The query of a frame (the reference's evaluation protocol, `--crop gt-box`): the sequence's `color/` crop (cut
by the projected 3D box under the true pose, as the reference's parser makes it) with its `intrin_ba/` K,
resized to the matcher's side (`EstimateConfig.size`; the resize's pixel-centre map goes into K). Any
`Matcher2D3D` (`eval.match_2d3d`: the OnePose++ matcher against an object model, or the SIFT baseline) gives
the 2D-3D matches; `ops.pnp.ransac_pnp` the pose (a failure is recorded with its reason, never an identity
pose); `ops.pnp.refine_pose` refines it on the inliers (points padded to size buckets, so every frame reuses
one compiled solve per bucket). The pose `T_cam_obj` does not depend on the crop: it is the camera's pose.

Records (`estimate_sequence`) are JSON-ready dicts: frame, status ("ok" or the PnP failure), matches,
inliers, T_cam_obj (4x4 list or None), seconds per stage (match, pnp, refine) and, where refined, error_px: the
inliers' RMS reprojection error under PnP's and the refined pose and which one was kept (the refined one only
where it is not worse: the refinement never raises the error). `write_estimates` writes
them as `<out>/<sequence>/estimates.json` and each solved pose as `<out>/<sequence>/poses/<frame>.txt` (the
4x4 text format of `poses_ba/`); `frame_results` turns them into `eval.report.FrameResult`s against the
sequence's true poses (ADD(-S) and Proj2D where the object folder holds `model.ply`, `diameter.txt` and the
sequence `intrin/`).
"""

from __future__ import annotations

import functools
import json
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from onepose_jax.ops.pnp import PnPConfig, RefineConfig, ransac_pnp


@dataclass(frozen=True)
class EstimateConfig:
    """size: side of the query crops the matcher sees (multiple of 8); pnp: the PnP-RANSAC settings (the
    reference's threshold is 3.3 px on OnePose data, 8 px on OnePose_LowTexture, `ops.pnp.PNP_THRESHOLDS`);
    batch: frames per call of a batched matcher (`estimate_sequence`); crop: "gt-box" (the reference's
    protocol: `color/` crops cut by the true pose) or "detect" (full frames, `estimate_sequence_detect`); refine: refine each solved pose on its
    inliers (`refine_config`)."""

    size: int = 256
    batch: int = 4
    crop: str = "gt-box"
    pnp: PnPConfig = field(default_factory=PnPConfig)
    refine: bool = True
    refine_config: RefineConfig = field(default_factory=RefineConfig)

    def __post_init__(self) -> None:
        if self.size < 64 or self.size % 8:
            raise ValueError(f"size must be a multiple of 8 and >= 64, got {self.size}")
        if self.crop not in ("gt-box", "detect"):
            raise ValueError(f"crop must be 'gt-box' or 'detect', got {self.crop!r}")
        if self.batch < 1:
            raise ValueError(f"batch must be >= 1, got {self.batch}")


def query_views(seq_dir: str | Path, size: int) -> Iterator[tuple[str, np.ndarray, np.ndarray, np.ndarray]]:
    """(frame name, image [size, size] float32 in [0, 1], K of that image, true T_cam_obj) of each frame of a
    OnePose-layout sequence: its `color/` crop resized (K from `intrin_ba/`)."""
    import cv2
    from onepose_jax.data.onepose import CaptureError, read_sequence

    seq = read_sequence(seq_dir)
    for i, name in enumerate(seq.names):
        crop = cv2.imread(str(seq.image_paths[i]), cv2.IMREAD_GRAYSCALE)
        if crop is None:
            raise CaptureError(f"{seq.image_paths[i]}: image cannot be decoded")
        if crop.shape[0] != crop.shape[1]:
            raise CaptureError(f"{seq.image_paths[i]}: color/ crops must be square, got {crop.shape}")
        r = size / crop.shape[0]
        image = cv2.resize(crop, (size, size), interpolation=cv2.INTER_AREA if r < 1 else cv2.INTER_LINEAR)
        K = np.array([[r, 0, (r - 1) / 2], [0, r, (r - 1) / 2], [0, 0, 1.0]]) @ seq.K_crop[i]
        yield name, image.astype(np.float32) / 255.0, K, seq.T_cam_obj[i]


@functools.cache
def _refine_program(config: RefineConfig):
    import jax
    from onepose_jax.ops.pnp import refine_pose

    return jax.jit(lambda T0, X, x, K, w: refine_pose(T0, X, x, K, w, config))


#: the smallest point bucket of `refine_padded`: one compiled solve for up to 256 inliers (a frame's usual
#: count); the solve's cost at this size is well under a millisecond, its compilation a few seconds
REFINE_MIN_BUCKET = 256


def refine_padded(T0: np.ndarray, points3d: np.ndarray, points2d: np.ndarray, K: np.ndarray,
                  config: RefineConfig | None = None) -> tuple[np.ndarray, int]:
    """`ops.pnp.refine_pose` of k matches, padded to a size bucket (`nets.points.point_bucket`, at least
    `REFINE_MIN_BUCKET`) with zero weights; returns (pose [4, 4] float64, optimistix result code)."""
    import jax.numpy as jnp
    from onepose_jax.nets.points import point_bucket

    config = RefineConfig() if config is None else config
    k = len(points3d)
    n = point_bucket(k, minimum=REFINE_MIN_BUCKET)
    X = np.zeros((n, 3), np.float32)
    x = np.zeros((n, 2), np.float32)
    w = np.zeros(n, bool)
    X[:k], x[:k], w[:k] = points3d, points2d, True
    X[k:] = points3d[:1]  # padding rows repeat a real point (finite projections), weight 0
    x[k:] = points2d[:1]
    T, code = _refine_program(config)(jnp.asarray(T0, jnp.float32), jnp.asarray(X), jnp.asarray(x),
                                      jnp.asarray(K, jnp.float32), jnp.asarray(w))
    return np.asarray(T, np.float64), int(code)


def _solve(pts3d: np.ndarray, pts2d: np.ndarray, K: np.ndarray, config: EstimateConfig,
           match_seconds: float) -> dict[str, Any]:
    """PnP-RANSAC and the optional refinement of one frame's matches -> the frame's record (without its name)."""
    t1 = time.perf_counter()
    pnp = ransac_pnp(pts3d, pts2d, K, config.pnp)
    t2 = time.perf_counter()
    T, status = pnp.T_cam_obj, pnp.status
    seconds = {"match": match_seconds, "pnp": t2 - t1}
    extra = {}
    if pnp.ok and config.refine and pnp.inliers.sum() >= 3:
        X, x = pts3d[pnp.inliers], pts2d[pnp.inliers]
        T_ref, _ = refine_padded(pnp.T_cam_obj, X, x, K, config.refine_config)
        before, after = inlier_error(pnp.T_cam_obj, X, x, K), inlier_error(T_ref, X, x, K)
        # the refinement never leaves a pose with a larger error than PnP's (a float32 solve can end there)
        if np.isfinite(after) and after <= before:
            T = T_ref
        extra = {"error_px": {"pnp": _finite(before), "refined": _finite(after),
                              "kept": "refined" if T is T_ref else "pnp"}}
        seconds["refine"] = time.perf_counter() - t2
    return {"status": status, "matches": int(len(pts3d)), "inliers": int(pnp.inliers.sum()),
            "T_cam_obj": None if T is None else T.tolist(), "seconds": seconds, **extra}


def _finite(v: float) -> float | None:
    return v if np.isfinite(v) else None


def inlier_error(T: np.ndarray, points3d: np.ndarray, points2d: np.ndarray, K: np.ndarray) -> float:
    """Root-mean-square reprojection error (px, float64) of matches under a pose; inf where a point is at or
    behind the camera."""
    from onepose_jax.ops.geometry import project, transform_points

    uv, z = project(np.asarray(K, np.float64), transform_points(np.asarray(T, np.float64),
                                                                 np.asarray(points3d, np.float64)))
    if np.any(z <= 0):
        return float("inf")
    return float(np.sqrt(np.mean(np.sum((uv - np.asarray(points2d, np.float64)) ** 2, axis=-1))))


def _warm_refine(K: np.ndarray, config: RefineConfig) -> None:
    """Compile the refinement's smallest bucket on a made-up frame (4 points in front of the camera)."""
    X = np.array([[0, 0, 1.0], [0.1, 0, 1], [0, 0.1, 1], [0.1, 0.1, 1.1]])
    x = X[:, :2] / X[:, 2:] * K[0, 0] + K[:2, 2]
    refine_padded(np.eye(4), X, x, K, config)


def estimate_sequence(match, seq_dir: str | Path, config: EstimateConfig = EstimateConfig(), *,
                      warmup: bool = True) -> list[dict[str, Any]]:
    """Per-frame records of a query sequence (see the module docstring); `match` is a `Matcher2D3D`.

    A matcher with a `batch` method (`eval.match_2d3d.NetMatcher2D3D`) gets the frames `config.batch` at a
    time, and each frame's match seconds are its share of its batch's. With `warmup`, such a matcher first
    runs once, untimed, on the first batch, and the refinement once on a made-up frame (their compilation),
    so the seconds are steady-state ones.
    """
    views = list(query_views(seq_dir, config.size))
    matches: list[tuple[np.ndarray, np.ndarray, float]] = []
    if warmup and views and config.refine:
        _warm_refine(views[0][2], config.refine_config)
    if hasattr(match, "batch"):
        images = np.stack([v[1] for v in views]) if views else np.zeros((0, config.size, config.size), np.float32)
        if warmup and len(images):
            match.batch(images[:config.batch])
        for start in range(0, len(images), config.batch):
            chunk = images[start:start + config.batch]
            t0 = time.perf_counter()
            found = match.batch(chunk)
            share = (time.perf_counter() - t0) / len(chunk)
            matches += [(p, x, share) for p, x in found]
    else:
        for _, image, _, _ in views:
            t0 = time.perf_counter()
            p, x = match(image)
            matches.append((p, x, time.perf_counter() - t0))
    return [{"frame": name, **_solve(p, x, K, config, sec)}
            for (name, _, K, _), (p, x, sec) in zip(views, matches, strict=True)]


def estimate_sequence_detect(match, seq_dir: str | Path, detector, corners_obj: np.ndarray,
                             config: EstimateConfig = EstimateConfig(), *, warmup: bool = True) -> list[dict[str, Any]]:
    """Per-frame records of a query sequence found without ground truth (`--crop detect`,
    `eval.detect`): the full frames of `color_full/` with `intrin/`, the first frame (and any after a frame
    without a pose or with fewer PnP inliers than `detector.config.redetect_inliers`) placed by `detector`
    (an `eval.detect.Detector`), the others cropped by the object's 3D box `corners_obj` [8, 3] projected
    under the previous frame's pose. Each crop follows the reference's rule (`data.crop.plan_box_crop`) at
    `config.size`. Records add "crop" ("detect" or "track") and "box" (or null) to `estimate_sequence`'s; a
    frame where the detector places nothing is the failure "not-detected". Frames go one at a time (each crop
    needs the previous pose). With `warmup`, the detector and the matcher run once untimed on the first frame.
    """
    import cv2
    from onepose_jax.data.crop import plan_box_crop
    from onepose_jax.data.onepose import CaptureError, read_full_frames
    from onepose_jax.eval.detect import track_box

    names, paths, K_full = read_full_frames(seq_dir)

    def gray(i: int) -> np.ndarray:
        im = cv2.imread(str(paths[i]), cv2.IMREAD_GRAYSCALE)
        if im is None:
            raise CaptureError(f"{paths[i]}: image cannot be decoded")
        return im

    def crop(frame: np.ndarray, box: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = plan_box_crop(box, config.size)
        return c.image(frame).astype(np.float32) / 255.0, c.intrinsics(K)

    if warmup and names:
        if config.refine:
            _warm_refine(K_full[0], config.refine_config)
        first = gray(0)
        found = detector.detect(first)
        match(crop(first, found.box if found is not None else np.array([0, 0, 8, 8]), K_full[0])[0])
    records: list[dict[str, Any]] = []
    T_prev, inliers_prev = None, 0
    for i, name in enumerate(names):
        t0 = time.perf_counter()
        frame = gray(i)
        box = None
        how = "track"
        if T_prev is not None and inliers_prev >= detector.config.redetect_inliers:
            box = track_box(corners_obj, T_prev, K_full[i])
        if box is None:
            how = "detect"
            found = detector.detect(frame)
            box = None if found is None else found.box
        if box is None:
            records.append({"frame": name, "status": "not-detected", "matches": 0, "inliers": 0, "T_cam_obj": None,
                            "seconds": {"crop": time.perf_counter() - t0}, "crop": how, "box": None})
            T_prev, inliers_prev = None, 0
            continue
        image, K = crop(frame, box, K_full[i])
        t1 = time.perf_counter()
        pts3d, pts2d = match(image)
        rec = {"frame": name, **_solve(pts3d, pts2d, K, config, time.perf_counter() - t1)}
        rec["seconds"] = {"crop": t1 - t0, **rec["seconds"]}
        rec.update(crop=how, box=[int(v) for v in box])
        records.append(rec)
        T_prev = None if rec["T_cam_obj"] is None else np.asarray(rec["T_cam_obj"])
        inliers_prev = rec["inliers"]
    return records


def write_estimates(out: str | Path, sequence: str, records: list[dict[str, Any]]) -> Path:
    """`<out>/<sequence>/estimates.json` and `poses/<frame>.txt` for each solved frame; returns the folder."""
    from onepose_jax.ops.files import atomic_write_text

    folder = Path(out) / sequence
    (folder / "poses").mkdir(parents=True, exist_ok=True)
    for r in records:
        if r["T_cam_obj"] is not None:
            text = "\n".join(" ".join(f"{v:.10g}" for v in row) for row in r["T_cam_obj"]) + "\n"
            atomic_write_text(folder / "poses" / f"{r['frame']}.txt", text)
    atomic_write_text(folder / "estimates.json", json.dumps(records, indent=1) + "\n")
    return folder


def frame_results(records: list[dict[str, Any]], seq_dir: str | Path, object_name: str | None = None) -> list:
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
        i = index[r["frame"]]
        T = None if r["T_cam_obj"] is None else np.asarray(r["T_cam_obj"])
        out.append(evaluate_frame(object_name or obj_dir.name, seq_dir.name, r["frame"], seq.T_cam_obj[i], T,
                                  failure=None if r["status"] == "ok" else r["status"],
                                  model_points=points if diameter is not None else None, diameter_m=diameter,
                                  K_full=None if seq.K_full is None else seq.K_full[i], timings=r["seconds"]))
    return out


def sift_baseline(model, work: str | Path, size: int):
    """The SIFT 2D-3D baseline (`eval.match_2d3d.sift_matcher_2d3d`) on a SIFT SfM of the reference images an
    object model was built from (its provenance: the capture, sequences and down-ratio), at `size`; work holds
    the SIFT SfM's COLMAP files."""
    from onepose_jax.eval.match_2d3d import sift_matcher_2d3d
    from onepose_jax.eval.sfm_eval import sift_sfm
    from onepose_jax.sfm.reconstruct import ReconstructConfig

    prov = model.provenance
    if prov.get("builder") != "sfm" or "capture" not in prov:
        raise ValueError("the SIFT baseline needs an object model written by `onepose reconstruct` (its "
                         "provenance names the capture and the reference images)")
    cfg = prov.get("config", {})
    sfm = sift_sfm(prov["capture"], Path(work), ReconstructConfig(sequences=tuple(cfg.get("sequences", (0,))),
                                                                down_ratio=int(cfg.get("down_ratio", 1)),
                                                                image_size=size))
    return sift_matcher_2d3d(sfm["points"], sfm["descriptors"])


#: k of the k cm - k deg success-rate curves (`estimate_methods`' cm_degree_curve.png)
CURVE_KS = np.arange(1.0, 11.0)


def estimate_methods(methods: dict[str, Any], sequences: list[Path], out: str | Path,
                     config: EstimateConfig = EstimateConfig(), *, pictures: bool = True, detector=None,
                     log=None) -> dict[str, Any]:
    """Every method (name -> `Matcher2D3D`) on every query sequence, written and scored the same way.

    Per method (in `out/<method>/` when there are several, else in `out/`): `write_estimates` per sequence,
    results.json / results.csv / summary.txt (`eval.report.write_report`) and, with `pictures`,
    `pictures/<object>__<sequence>.png` (evenly spaced frames with the true box in green and the estimate in
    blue, on the sequence's `color/` crops). With `pictures`, also `out/cm_degree_curve.png`: each method's
    k cm - k deg success rate (mean over objects) against k. With `config.crop == "detect"`, `detector` (an
    `eval.detect.Detector` of the model's reference views) finds the object in each sequence's full frames.
    A sequence without true poses (no `poses_ba/`) gets its estimates written but is not scored. Returns
    {method: (eval.report.Summary, its scored eval.report.FrameResults)} (methods with no scored frame are
    left out).
    """
    from onepose_jax.data.onepose import read_sequence
    from onepose_jax.eval import pictures as P
    from onepose_jax.eval.detect import read_corners
    from onepose_jax.eval.report import write_report

    out = Path(out)
    log = log or (lambda line: print(line, flush=True))
    seqs = {(Path(s).parent.name, Path(s).name): Path(s) for s in sequences}
    read = functools.cache(read_sequence)

    def _crop(fr):
        """(RGB crop of `color/`, its K) of one scored frame."""
        import cv2

        seq = read(seqs[(fr.object, fr.sequence)])
        i = seq.names.index(fr.frame)
        return cv2.cvtColor(cv2.imread(str(seq.image_paths[i])), cv2.COLOR_BGR2RGB), seq.K_crop[i]

    def corners(obj: str) -> np.ndarray:
        return read_corners(next(p.parent for (o, _), p in seqs.items() if o == obj))

    summaries, curves = {}, {}
    for method, match in methods.items():
        folder = out / method if len(methods) > 1 else out
        frames = []
        solved = total = 0
        for s in sequences:
            if config.crop == "detect":
                if detector is None:
                    raise ValueError("crop 'detect' needs a detector (eval.detect.Detector)")
                records = estimate_sequence_detect(match, s, detector, read_corners(Path(s).parent), config)
            else:
                records = estimate_sequence(match, s, config)
            write_estimates(folder, Path(s).name, records)
            solved += sum(r["T_cam_obj"] is not None for r in records)
            total += len(records)
            if (Path(s) / "poses_ba").is_dir():
                frames += frame_results(records, s)
        log(f"{method}: {solved} of {total} frames solved")
        if not frames:
            continue
        summaries[method] = (write_report(folder, frames), frames)
        if pictures:
            P.write_summary_sheets(folder / "pictures", frames, load_image=lambda fr: _crop(fr)[0],
                                   intrinsics=lambda fr: _crop(fr)[1], corners=corners)
            curves[method] = (CURVE_KS, P.cm_degree_curve(frames, CURVE_KS))
    if pictures and curves:
        P.plot_success_curves(out / "cm_degree_curve.png", curves, "k (cm, deg)",
                              title="k cm - k deg success (mean over objects)")
    return summaries
