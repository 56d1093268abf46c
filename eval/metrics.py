"""Pose and reconstruction metrics of the OnePose++ evaluation (SPEC.md section 4), in numpy.

Conventions: poses are `T_cam_obj` (object -> camera, 4x4 or 3x4, metres), rotation errors in
degrees, translation errors in centimetres, ADD/ADD-S distances in metres, Proj2D in pixels of the
full image, point-cloud thresholds in millimetres. A failed frame (no pose) is passed as `None`
and every success test counts it as a failure.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import trimesh
from onepose_jax.ops.geometry import assert_rigid, make_transform, project, rotation_error_deg
from scipy.spatial import cKDTree

# Length units the reference accepts for poses (`metric_utils.py:query_pose_error`), as cm per unit.
_CM_PER_UNIT = {"m": 100.0, "cm": 1.0, "mm": 0.1}


@dataclass(frozen=True)
class Thresholds:
    """Success thresholds; the defaults are the reference's (SPEC.md section 4)."""

    cm_degree: tuple[float, ...] = (1.0, 3.0, 5.0)
    """k of the "k cm-k deg" success rates: R_err < k deg and t_err < k cm"""
    add_fraction: float = 0.1
    """ADD(-S) success below this fraction of the object diameter"""
    proj2d_px: float = 5.0
    """Proj2D success below this mean reprojection distance (pixels, full image)"""
    point_cloud_mm: tuple[float, ...] = (1.0, 3.0, 5.0)
    """accuracy / completeness radii of point clouds (mm)"""


REFERENCE_THRESHOLDS = Thresholds()


def rotation_matrix(axis: Sequence[float], angle_deg: float) -> np.ndarray:
    """Rotation about `axis` (3,, any length > 0) by `angle_deg` degrees; returns R (3, 3), Rodrigues."""
    axis = np.asarray(axis, dtype=np.float64)
    norm = np.linalg.norm(axis)
    if axis.shape != (3,) or norm == 0:
        raise ValueError(f"rotation axis must be a non-zero 3-vector, got {axis!r}")
    k = axis / norm
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    a = np.deg2rad(angle_deg)
    return np.eye(3) + np.sin(a) * kx + (1.0 - np.cos(a)) * (kx @ kx)


def pose_matrix(R: np.ndarray, t: Sequence[float]) -> np.ndarray:
    """Stack R (3, 3) and t (3,) into a 4x4 homogeneous transform (float64; `ops.geometry.make_transform`)."""
    return make_transform(np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64).reshape(3))


def as_pose(T: np.ndarray, name: str = "pose", tol: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Validate a rigid transform (4, 4) or (3, 4) with the one rigidity check (`ops.geometry.assert_rigid`);
    returns (R (3, 3), t (3,)) as float64. Raises ValueError naming `name` and what is wrong."""
    T = assert_rigid(T, tol=tol, name=name, allow_3x4=True)
    return T[:3, :3], T[:3, 3]


def pose_errors(T_est: np.ndarray | None, T_gt: np.ndarray, unit: str = "m") -> tuple[float, float]:
    """Rotation error (deg) and translation error (cm) of T_est against T_gt (both `T_cam_obj`).

    `unit` is the length unit of the translations ("m", "cm", "mm"). A missing estimate gives (inf, inf).
    """
    if unit not in _CM_PER_UNIT:
        raise ValueError(f"unit must be one of {sorted(_CM_PER_UNIT)}, got {unit!r}")
    R_gt, t_gt = as_pose(T_gt, "T_gt")
    if T_est is None:
        return float("inf"), float("inf")
    R_est, t_est = as_pose(T_est, "T_est")
    t_err = float(np.linalg.norm(t_est - t_gt)) * _CM_PER_UNIT[unit]
    return float(rotation_error_deg(R_est, R_gt)), t_err


def cm_degree_success(R_err_deg: float, t_err_cm: float, k: float) -> bool:
    """k cm-k deg success: R_err < k and t_err < k (strict, as the reference); NaN/inf fail."""
    return bool(R_err_deg < k and t_err_cm < k)


def _model_points(points: np.ndarray) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise ValueError(f"model points must be a non-empty [N, 3] array, got shape {points.shape}")
    return points


def _transform(points: np.ndarray, T: np.ndarray, name: str) -> np.ndarray:
    R, t = as_pose(T, name)
    return points @ R.T + t


def add_error(points: np.ndarray, T_est: np.ndarray | None, T_gt: np.ndarray) -> float:
    """ADD: mean distance between model points [N, 3] under T_est and T_gt (same unit as t); inf if failed."""
    points = _model_points(points)
    gt = _transform(points, T_gt, "T_gt")
    if T_est is None:
        return float("inf")
    est = _transform(points, T_est, "T_est")
    return float(np.linalg.norm(est - gt, axis=1).mean())


def adds_error(points: np.ndarray, T_est: np.ndarray | None, T_gt: np.ndarray) -> float:
    """ADD-S: mean over GT-posed points of the distance to the nearest estimated-posed point; inf if failed.

    Direction as the reference (`metric_utils.py:add_metric`, syn=True): KD-tree on the estimated
    points, queried with the ground-truth ones. For symmetric objects.
    """
    points = _model_points(points)
    gt = _transform(points, T_gt, "T_gt")
    if T_est is None:
        return float("inf")
    est = _transform(points, T_est, "T_est")
    dist, _ = cKDTree(est).query(gt, k=1)
    return float(dist.mean())


def proj2d_error(points: np.ndarray, T_est: np.ndarray | None, T_gt: np.ndarray, K_full: np.ndarray) -> float:
    """Proj2D: mean pixel distance of model points [N, 3] projected with T_est vs T_gt; inf if failed.

    K_full (3, 3) must be the full-image intrinsics (`intrin/`), not the crop's (SPEC.md section 4).
    """
    points = _model_points(points)
    gt = project(K_full, _transform(points, T_gt, "T_gt"))[0]
    if T_est is None:
        return float("inf")
    est = project(K_full, _transform(points, T_est, "T_est"))[0]
    return float(np.linalg.norm(est - gt, axis=1).mean())


def mesh_diameter(points: np.ndarray) -> float:
    """Largest distance between two of the points [N, 3] (exact, via the convex hull where N > 3)."""
    points = _model_points(points)
    if len(points) > 4:
        try:
            points = points[trimesh.convex.convex_hull(points).vertices]
        except Exception:  # degenerate (flat) sets have no 3D hull; fall back to all points
            pass
    best = 0.0
    for start in range(0, len(points), 1024):  # chunked so a large hull-less set stays in memory
        diffs = points[start : start + 1024, None, :] - points[None, :, :]
        best = max(best, float(np.sqrt((diffs**2).sum(-1)).max()))
    return best


# ---------------------------------------------------------------- point clouds against a mesh


def _closest_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Exact closest points on triangles (a, b, c) to points p, all [M, 3]; returns [M, 3].

    Voronoi-region test of the vertex, edge and face regions (Ericson, Real-Time Collision
    Detection, section 5.1.5), evaluated for all rows and selected in the order of the tests.
    """
    ab, ac = b - a, c - a
    ap, bp, cp = p - a, p - b, p - c

    def dot(x, y):
        return np.einsum("ij,ij->i", x, y)

    d1, d2 = dot(ab, ap), dot(ac, ap)
    d3, d4 = dot(ab, bp), dot(ac, bp)
    d5, d6 = dot(ab, cp), dot(ac, cp)
    vc = d1 * d4 - d3 * d2
    vb = d5 * d2 - d1 * d6
    va = d3 * d6 - d5 * d4
    with np.errstate(divide="ignore", invalid="ignore"):
        v_ab = d1 / (d1 - d3)
        w_ac = d2 / (d2 - d6)
        w_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        denom = va + vb + vc
        v_in, w_in = vb / denom, vc / denom
    conds = [
        (d1 <= 0) & (d2 <= 0),
        (d3 >= 0) & (d4 <= d3),
        (vc <= 0) & (d1 >= 0) & (d3 <= 0),
        (d6 >= 0) & (d5 <= d6),
        (vb <= 0) & (d2 >= 0) & (d6 <= 0),
        (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0),
    ]
    choices = [a, b, a + v_ab[:, None] * ab, c, a + w_ac[:, None] * ac, b + w_bc[:, None] * (c - b)]
    interior = a + v_in[:, None] * ab + w_in[:, None] * ac
    out = interior.copy()
    done = np.zeros(len(p), dtype=bool)
    for cond, choice in zip(conds, choices, strict=True):
        take = cond & ~done
        out[take] = choice[take]
        done |= take
    return out


def _nearest_on_class(points, upper, tri, tree, r_class, max_pairs):
    """Minimum exact distance [P] from points [P, 3] to the triangles of one radius class (inf if none reach)."""
    lists = tree.query_ball_point(points, upper + r_class * (1 + 1e-9) + 1e-12)
    counts = np.array([len(x) for x in lists])
    if counts.sum() > max_pairs and len(points) > 1:  # keep the pair arrays bounded in memory
        half = len(points) // 2
        return np.concatenate(
            [
                _nearest_on_class(points[:half], upper[:half], tri, tree, r_class, max_pairs),
                _nearest_on_class(points[half:], upper[half:], tri, tree, r_class, max_pairs),
            ]
        )
    best = np.full(len(points), np.inf)
    if counts.sum() == 0:
        return best
    pt_idx = np.repeat(np.arange(len(points)), counts)
    tri_idx = np.concatenate([np.asarray(x, dtype=np.int64) for x in lists])
    p = points[pt_idx]
    closest = _closest_on_triangles(p, tri[tri_idx, 0], tri[tri_idx, 1], tri[tri_idx, 2])
    np.minimum.at(best, pt_idx, np.linalg.norm(closest - p, axis=1))
    return best


def point_mesh_distance(points: np.ndarray, mesh: trimesh.Trimesh, max_pairs: int = 4_000_000) -> np.ndarray:
    """Exact Euclidean distance from each point [N, 3] to the triangle surface of `mesh`; returns [N].

    Exact, not sampled: the distance to the nearest mesh vertex bounds the answer from above, so
    only triangles whose bounding sphere (centroid, radius) reaches within that bound can hold the
    closest point; those are tested with the exact point-triangle distance. Triangles are grouped
    by radius (factors of 2) so one large face does not widen the search for all the others.
    `max_pairs` bounds the point-triangle pairs held at once. Zero-area faces are ignored (their
    edges belong to neighbouring faces or are measure zero).
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be [N, 3], got shape {points.shape}")
    faces = np.asarray(mesh.faces)[np.asarray(mesh.area_faces) > 0]
    if len(faces) == 0:
        raise ValueError("mesh has no faces of non-zero area")
    if len(points) == 0:
        return np.zeros(0)
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    tri = vertices[faces]  # [F, 3, 3]
    centroids = tri.mean(axis=1)
    radii = np.linalg.norm(tri - centroids[:, None, :], axis=2).max(axis=1)
    upper, _ = cKDTree(vertices[np.unique(faces)]).query(points, k=1)
    # radius classes: floor(log2(r / r_max)), the smallest ones merged so there are at most 12
    cls = np.clip(np.floor(np.log2(radii / radii.max())), -11, 0).astype(int)
    best = np.full(len(points), np.inf)
    for c in np.unique(cls):
        members = np.flatnonzero(cls == c)
        tree = cKDTree(centroids[members])
        best = np.minimum(
            best, _nearest_on_class(points, upper, tri[members], tree, float(radii[members].max()), max_pairs)
        )
    return best


def sample_surface(mesh: trimesh.Trimesh, count: int, seed: int = 0) -> np.ndarray:
    """`count` points [count, 3] drawn area-uniformly on the mesh surface, reproducibly from `seed`."""
    if count <= 0:
        raise ValueError(f"count must be positive, got {count}")
    samples, _ = trimesh.sample.sample_surface(mesh, count, seed=seed)
    return np.asarray(samples, dtype=np.float64)


def point_cloud_accuracy(
    points: np.ndarray, mesh: trimesh.Trimesh, thresholds_mm: Sequence[float] = Thresholds.point_cloud_mm
) -> dict[float, float]:
    """Fraction of reconstructed points [N, 3] (metres) within each threshold (mm) of the mesh surface.

    An empty reconstruction has accuracy 0 at every threshold (nothing reconstructed is not accurate).
    """
    return _fraction_within(point_mesh_distance(points, mesh) * 1000.0, thresholds_mm)


def point_cloud_completeness(
    points: np.ndarray,
    mesh: trimesh.Trimesh,
    thresholds_mm: Sequence[float] = Thresholds.point_cloud_mm,
    num_samples: int = 20000,
    seed: int = 0,
) -> dict[float, float]:
    """Fraction of surface samples (seeded, area-uniform) within each threshold (mm) of a reconstructed point.

    points [N, 3] in metres; an empty reconstruction has completeness 0 at every threshold.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be [N, 3], got shape {points.shape}")
    if len(points) == 0:
        return _fraction_within(np.zeros(0), thresholds_mm)
    samples = sample_surface(mesh, num_samples, seed=seed)
    return _fraction_within(cKDTree(points).query(samples, k=1)[0] * 1000.0, thresholds_mm)


def _fraction_within(dist_mm: np.ndarray, thresholds_mm: Sequence[float]) -> dict[float, float]:
    """Fraction of distances [M] (mm) below each threshold, strictly; 0 at every threshold when M = 0."""
    if len(dist_mm) == 0:
        return {float(k): 0.0 for k in thresholds_mm}
    return {float(k): float(np.mean(dist_mm < k)) for k in thresholds_mm}


def point_cloud_metrics(
    points: np.ndarray,
    mesh: trimesh.Trimesh,
    thresholds_mm: Sequence[float] = Thresholds.point_cloud_mm,
    num_samples: int = 20000,
    seed: int = 0,
) -> dict[str, float]:
    """Accuracy and completeness of a reconstruction [N, 3] (m) against `mesh`, as one flat record.

    Keys: "num_points", "acc@<k>mm", "comp@<k>mm" (fractions) and "median_dist_mm" (NaN if empty).
    """
    acc = point_cloud_accuracy(points, mesh, thresholds_mm)
    comp = point_cloud_completeness(points, mesh, thresholds_mm, num_samples=num_samples, seed=seed)
    dist = point_mesh_distance(points, mesh)
    out = {
        "num_points": float(len(dist)),
        "median_dist_mm": float(np.median(dist) * 1000) if len(dist) else math.nan,
    }
    out.update({f"acc@{k:g}mm": v for k, v in acc.items()})
    out.update({f"comp@{k:g}mm": v for k, v in comp.items()})
    return out
