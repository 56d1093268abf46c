"""Point-cloud quality of the keypoint-free SfM against the true mesh, beside a SIFT SfM with the same poses.

For each rendered object (a capture of `data/synth` holds its mesh as `model.ply`): our coarse and refined
clouds (`sfm.reconstruct`) and a keypoint baseline (SIFT features of the same reference images, ratio-test
matches on the same covisibility pairs, the same pycolmap triangulation with the known poses and the same
box filter, track-length filter and merge) are scored with `eval.metrics.point_cloud_metrics`: accuracy
(fraction of points within 1, 3, 5 mm of the mesh) and completeness (fraction of surface samples within those
distances of a point).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
from onepose_jax.ops.files import atomic_write_text, read_ply_points
from onepose_jax.sfm.reconstruct import ReconstructConfig, read_capture, reconstruct


def sift_matches(images: np.ndarray, pairs: np.ndarray, ratio: float = 0.8, max_features: int = 4000):
    """SIFT keypoints [K_i, 2] per image (OpenCV pixel centres) and ratio-test, mutually consistent index matches
    [M_p, 2] per pair."""
    import cv2

    sift = cv2.SIFT_create(nfeatures=max_features)
    kps, descs = [], []
    for img in images:
        k, d = sift.detectAndCompute((np.clip(img, 0, 1) * 255).astype(np.uint8), None)
        kps.append(np.array([p.pt for p in k], np.float64).reshape(-1, 2))
        descs.append(np.zeros((0, 128), np.float32) if d is None else d)
    bf = cv2.BFMatcher(cv2.NORM_L2)
    out = []
    for i, j in np.asarray(pairs).tolist():
        if len(descs[i]) < 2 or len(descs[j]) < 2:
            out.append(np.zeros((0, 2), np.int64))
            continue
        fwd = bf.knnMatch(descs[i], descs[j], k=2)
        bwd = {m[0].queryIdx: m[0].trainIdx for m in bf.knnMatch(descs[j], descs[i], k=2) if len(m) == 2}
        rows = [(m[0].queryIdx, m[0].trainIdx) for m in fwd
                if len(m) == 2 and m[0].distance < ratio * m[1].distance and bwd.get(m[0].trainIdx) == m[0].queryIdx]
        out.append(np.asarray(rows, np.int64).reshape(-1, 2))
    return kps, out


def sift_sfm(obj_dir: str | Path, work: str | Path, config: ReconstructConfig) -> dict[str, Any]:
    """The keypoint baseline: its cloud [P, 3] after the same post-processing as ours, and counts."""
    from onepose_jax.sfm.pairs import covis_from_pose
    from onepose_jax.sfm.reconstruct import _postprocess
    from onepose_jax.sfm.triangulate import triangulate

    cap = read_capture(obj_dir, config)
    pairs = covis_from_pose(cap.T_cam_obj, cap.sequence, config.covis_num, config.min_rotation,
                            every_neighbour=config.every_neighbour)
    kps, matches = sift_matches(cap.images, pairs)
    # SIFT positions are OpenCV pixel centres; `triangulate` adds COLMAP's +0.5, as for the grid points
    tri = triangulate(Path(work), list(cap.names), cap.K, cap.T_cam_obj, (cap.images.shape[2], cap.images.shape[1]),
                      kps, pairs, matches, verification=config.verification)
    report: dict[str, Any] = {"matches": int(sum(len(m) for m in matches)), "triangulated": int(len(tri.points))}
    if len(tri.points) == 0:
        return {"points": np.zeros((0, 3)), **report}
    pts, _, _, _ = _postprocess(tri.points, tri.obs_point, tri.obs_image, cap.box, config, report, "sift")
    return {"points": pts, **report}


def evaluate_objects(captures: list[Path], out: Path, loftr, config: ReconstructConfig, *, weights_id: str = "",
                     progress: bool = False) -> dict[str, Any]:
    """Reconstruct each capture (ours and SIFT) and score the coarse, refined and SIFT clouds against its mesh;
    writes `out/<object>/` (our model folders) and `out/sfm_eval.json`; returns the results."""
    import trimesh
    from onepose_jax.eval.metrics import point_cloud_metrics

    results: dict[str, Any] = {"config": asdict(config), "weights": weights_id, "objects": {}}
    for cap in captures:
        cap = Path(cap)
        mesh = trimesh.load(str(cap / "model.ply"), force="mesh", process=False)
        t0 = time.perf_counter()
        _, report = reconstruct(cap, out / cap.name, loftr, config, weights_id=weights_id, progress=progress)
        t_ours = time.perf_counter() - t0
        t0 = time.perf_counter()
        sift = sift_sfm(cap, out / cap.name / "sift_colmap", config)
        t_sift = time.perf_counter() - t0
        clouds = {"coarse": read_ply_points(out / cap.name / "model_coarse.ply"),
                  "refined": read_ply_points(out / cap.name / "model_refined.ply"), "sift": sift["points"]}
        render = json.loads((cap / "render.json").read_text()) if (cap / "render.json").is_file() else {}
        results["objects"][cap.name] = {
            "texture": ("unknown" if "textured" not in render else "textured" if render["textured"] else "low-texture"),
            "seconds": {"ours": t_ours, "sift": t_sift},
            "ours_report": {k: report[k] for k in ("frames", "points", "stages")},
            "sift_report": {k: v for k, v in sift.items() if k != "points"},
            **{name: point_cloud_metrics(p, mesh) for name, p in clouds.items()},
        }
        atomic_write_text(out / "sfm_eval.json", json.dumps(results, indent=1, default=float) + "\n")
    return results


def table(results: dict[str, Any]) -> str:
    """One row per object and cloud: points, median distance, accuracy and completeness at 1 / 3 / 5 mm."""
    head = (f"{'object':32s} {'cloud':8s} {'points':>6s} {'median':>7s} {'acc@1':>6s} {'acc@3':>6s} {'acc@5':>6s} "
            f"{'comp@1':>6s} {'comp@3':>6s} {'comp@5':>6s}")
    rows = [head]
    for name, r in results["objects"].items():
        for cloud in ("coarse", "refined", "sift"):
            m = r[cloud]
            rows.append(f"{name:32s} {cloud:8s} {int(m['num_points']):6d} {m['median_dist_mm']:6.2f}m "
                        + " ".join(f"{m[f'acc@{k}mm']:6.3f}" for k in (1, 3, 5)) + " "
                        + " ".join(f"{m[f'comp@{k}mm']:6.3f}" for k in (1, 3, 5)))
    return "\n".join(rows)

