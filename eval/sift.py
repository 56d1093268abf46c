"""The SIFT baseline, in one place: SIFT features, the ratio-test matcher, a SIFT SfM with the known poses, and
the 2D-2D and 2D-3D SIFT matchers that `onepose evaluate`, `evaluate-sfm`, `evaluate-matcher`, `estimate
--baseline sift` and `evaluate-poses` put beside ours.

`ratio_test` is the one nearest-neighbour matcher of SIFT descriptors (Lowe's ratio test); `ratio_matches` adds
the mutual check the SfM uses; `sift_sfm` triangulates ratio-test matches on the SfM's own covisibility pairs
with the same pycolmap call, known poses and filters as ours (`sfm.triangulate`, `sfm.reconstruct`);
`sift_matcher_2d3d` matches a query's SIFT features to the points' mean descriptors (OnePose's 2D-3D matching
without its learned attention), and `sift_baseline` builds it for an object model.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
from jaxtyping import Float
from onepose_jax.pose.matchers import Matcher2D2D, Matcher2D3D, as_matcher_2d3d
from onepose_jax.sfm.reconstruct import ReconstructConfig, read_capture


def sift_features(images: np.ndarray, max_features: int = 4000) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """OpenCV SIFT keypoints [K_i, 2] (pixel centres) and descriptors [K_i, 128] float32 of images in [0, 1]."""
    import cv2

    sift = cv2.SIFT_create(nfeatures=max_features)
    kps, descs = [], []
    for img in images:
        k, d = sift.detectAndCompute((np.clip(img, 0, 1) * 255).astype(np.uint8), None)
        kps.append(np.array([p.pt for p in k], np.float64).reshape(-1, 2))
        descs.append(np.zeros((0, 128), np.float32) if d is None else d)
    return kps, descs



def ratio_test(desc0: np.ndarray, desc1: np.ndarray, ratio: float = 0.8) -> tuple[np.ndarray, np.ndarray]:
    """Index matches [M, 2] of desc0 rows to their nearest desc1 rows (L2) that pass the ratio test (nearest
    distance < `ratio` x second nearest), and each match's distance ratio [M] (nearest / second nearest)."""
    if len(desc0) < 1 or len(desc1) < 2:
        return np.zeros((0, 2), np.int64), np.zeros(0, np.float64)
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(np.ascontiguousarray(desc0, np.float32),
                                              np.ascontiguousarray(desc1, np.float32), k=2)
    keep = [(m.queryIdx, m.trainIdx, m.distance / max(n.distance, 1e-12))
            for m, n in (p for p in knn if len(p) == 2) if m.distance < ratio * n.distance]
    if not keep:
        return np.zeros((0, 2), np.int64), np.zeros(0, np.float64)
    arr = np.asarray(keep, np.float64)
    return arr[:, :2].astype(np.int64), arr[:, 2]


def ratio_matches(desc0: np.ndarray, desc1: np.ndarray, ratio: float = 0.8, mutual: bool = True) -> np.ndarray:
    """Index matches [M, 2] of desc0 rows to desc1 rows: `ratio_test`'s, and, with `mutual`, only those whose
    desc1 row has its desc0 row as nearest neighbour too."""
    keep, _ = ratio_test(desc0, desc1, ratio)
    if mutual and len(keep):
        bwd = {m[0].queryIdx: m[0].trainIdx
               for m in cv2.BFMatcher(cv2.NORM_L2).knnMatch(np.ascontiguousarray(desc1, np.float32),
                                                            np.ascontiguousarray(desc0, np.float32), k=1)}
        keep = np.asarray([(i, j) for i, j in keep.tolist() if bwd.get(j) == i], np.int64)
    return keep.reshape(-1, 2)


def sift_matches(images: np.ndarray, pairs: np.ndarray, ratio: float = 0.8, max_features: int = 4000):
    """SIFT keypoints [K_i, 2] per image (OpenCV pixel centres), descriptors [K_i, 128], and ratio-test,
    mutually consistent index matches [M_p, 2] per pair."""
    kps, descs = sift_features(images, max_features)
    out = [ratio_matches(descs[i], descs[j], ratio) if len(descs[i]) >= 2 else np.zeros((0, 2), np.int64)
           for i, j in np.asarray(pairs).tolist()]
    return kps, descs, out


def sift_sfm(obj_dir: str | Path, work: str | Path, config: ReconstructConfig) -> dict[str, Any]:
    """The keypoint baseline: its cloud [P, 3] after the same post-processing as ours, each point's mean SIFT
    descriptor [P, 128] over its observations, and counts."""
    from onepose_jax.sfm.pairs import covis_from_pose
    from onepose_jax.sfm.reconstruct import _postprocess
    from onepose_jax.sfm.triangulate import triangulate

    cap = read_capture(obj_dir, config)
    pairs = covis_from_pose(cap.T_cam_obj, cap.sequence, config.covis_num, config.min_rotation,
                            every_neighbour=config.every_neighbour)
    kps, descs, matches = sift_matches(cap.images, pairs)
    # SIFT positions are OpenCV pixel centres; `triangulate` adds COLMAP's +0.5, as for the grid points
    tri = triangulate(Path(work), list(cap.names), cap.K, cap.T_cam_obj, (cap.images.shape[2], cap.images.shape[1]),
                      kps, pairs, matches, verification=config.verification)
    report: dict[str, Any] = {"matches": int(sum(len(m) for m in matches)), "triangulated": int(len(tri.points))}
    if len(tri.points) == 0:
        return {"points": np.zeros((0, 3)), "descriptors": np.zeros((0, 128), np.float32), **report}
    pts, obs_point, obs_image, rows = _postprocess(tri.points, tri.obs_point, tri.obs_image, cap.box, config,
                                                   report, "sift")
    # each point's descriptor: the mean of its observations' SIFT descriptors (the OnePose-style 2D-3D baseline)
    obs_desc = np.stack([descs[i][k] for i, k in zip(obs_image, tri.obs_kp[rows], strict=True)]) if len(rows) else \
        np.zeros((0, 128), np.float32)
    sums = np.zeros((len(pts), 128))
    np.add.at(sums, obs_point, obs_desc)
    mean = (sums / np.maximum(np.bincount(obs_point, minlength=len(pts)), 1)[:, None]).astype(np.float32)
    return {"points": pts, "descriptors": mean, **report}



def to_uint8(image: np.ndarray) -> np.ndarray:
    """A grayscale image [H, W] in [0, 1] as uint8 (rounded), as the 2D-2D matchers and their pictures take it."""
    img = np.asarray(image)
    if img.ndim != 2:
        raise ValueError(f"matchers take grayscale images [H, W], got shape {img.shape}")
    return np.clip(np.rint(img.astype(np.float64) * 255.0), 0, 255).astype(np.uint8)


def sift_matcher(ratio: float = 0.8, max_features: int = 0) -> Matcher2D2D:
    """The 2D-2D baseline: OpenCV SIFT (`cv2.SIFT_create(nfeatures=max_features)`, 0 = all) matched by
    `ratio_test`; conf = 1 - d1 / d2 of the kept matches."""

    sift = cv2.SIFT_create(nfeatures=int(max_features))

    def match(image0: np.ndarray, image1: np.ndarray):
        kp0, des0 = sift.detectAndCompute(to_uint8(image0), None)
        kp1, des1 = sift.detectAndCompute(to_uint8(image1), None)
        empty = (np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32), np.zeros(0, np.float32))
        if des0 is None or des1 is None:
            return empty
        ij, dist_ratio = ratio_test(des0, des1, ratio)
        if not len(ij):
            return empty
        pts0 = np.array([kp0[i].pt for i in ij[:, 0]], np.float32)
        pts1 = np.array([kp1[j].pt for j in ij[:, 1]], np.float32)
        return pts0, pts1, (1.0 - dist_ratio).astype(np.float32)

    return match


def sift_matcher_2d3d(points: Float[np.ndarray, "P 3"], descriptors: Float[np.ndarray, "P 128"],
                      ratio: float = 0.8, max_features: int = 4000, side: int | None = None) -> Matcher2D3D:
    """The 2D-3D baseline as a `Matcher2D3D`: the query's SIFT features matched to the points' mean SIFT
    descriptors (`sift_sfm`) by `ratio_test` (OnePose's 2D-3D matching without its learned attention); side:
    the side of the SIFT SfM's images, the side its queries are taken at (None: any)."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    descriptors = np.asarray(descriptors, np.float32).reshape(-1, 128)
    if len(points) != len(descriptors):
        raise ValueError(f"{len(points)} points but {len(descriptors)} descriptors")

    def match(image: np.ndarray):
        kps, descs = sift_features(np.asarray(image)[None], max_features)
        m, _ = ratio_test(descs[0], descriptors, ratio)
        return points[m[:, 1]], kps[0][m[:, 0]]

    return as_matcher_2d3d(match, side)


def sift_baseline(model, work: str | Path, capture: str | Path | None = None) -> Matcher2D3D:
    """The SIFT 2D-3D baseline (`sift_matcher_2d3d`) on a SIFT SfM of the reference images an object model was
    built from, at the model's side (`sfm.ObjectModel.side`): the capture its provenance records (or `capture`,
    checked to be that capture: `sfm.object_model.reference_capture`), its sequences and down-ratio; work holds
    the SIFT SfM's COLMAP files."""
    from onepose_jax.sfm.object_model import reference_capture

    cap = reference_capture(model, capture, "the SIFT baseline")
    cfg = model.provenance.get("config", {})
    sfm = sift_sfm(cap, Path(work), ReconstructConfig(sequences=tuple(cfg.get("sequences", (0,))),
                                                      down_ratio=int(cfg.get("down_ratio", 1)), side=model.side))
    return sift_matcher_2d3d(sfm["points"], sfm["descriptors"], side=model.side)
