"""Track refinement (SPEC 2.4): greedy reference nodes, multi-view fine matching with LoFTR's refine mode, the
depth-only solve, and the update of points and observations.

Observation rows (`obs_point`, `obs_image`, `obs_kp`) index the images' keypoint lists, as `sfm.triangulate`
returns them.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from onepose_jax.sfm.depth_solve import (
    DepthSolution,
    DepthSolveConfig,
    Tracks,
    bucket,
    point_on_ray,
    solve_depths,
)


def greedy_reference_nodes(num_keypoints: list[int], obs_point: np.ndarray, obs_image: np.ndarray,
                           obs_kp: np.ndarray) -> np.ndarray:
    """The reference observation (a row of the observation arrays) of every point `[P]`.

    The reference's `get_keyframes_greedy`: repeatedly take the image with the most free registered keypoints
    (a stable sort, descending, of the images in their current order, initially by index), make each of its free
    keypoints the reference of its point, and mark the point's other observations as taken; until every point
    has a reference.
    """
    obs_point, obs_image, obs_kp = (np.asarray(a, np.int64) for a in (obs_point, obs_image, obs_kp))
    num_points = int(obs_point.max()) + 1 if obs_point.size else 0
    free = [np.zeros(n, bool) for n in num_keypoints]
    row_of = [dict() for _ in num_keypoints]
    for r, (img, kp) in enumerate(zip(obs_image.tolist(), obs_kp.tolist(), strict=True)):
        free[img][kp] = True
        row_of[img][kp] = r
    rows_of_point = [[] for _ in range(num_points)]
    for r, p in enumerate(obs_point.tolist()):
        rows_of_point[p].append(r)
    ref = np.full(num_points, -1, np.int64)
    order = list(range(len(num_keypoints)))
    counts = [int(f.sum()) for f in free]
    left = num_points
    while left:
        order.sort(key=lambda i: -counts[i])  # list.sort is stable
        key = order.pop(0)
        for kp in np.nonzero(free[key])[0].tolist():
            r = row_of[key][kp]
            p = obs_point[r]
            ref[p] = r
            left -= 1
            for other in rows_of_point[p]:
                if other != r:
                    free[obs_image[other]][obs_kp[other]] = False
        free[key][:] = False
        counts = [int(f.sum()) for f in free]
        if not order and left:
            raise RuntimeError("greedy reference nodes: images exhausted with points left (inconsistent tracks)")
    return ref


def _refine_stacked(model, fine, i0, k0, i1, k1, grid_hw):
    return model.refine_stacked(fine, grid_hw, i0, k0, i1, k1)


def track_groups(keypoints: list[np.ndarray], obs_point, obs_image, obs_kp, ref_row: np.ndarray
                 ) -> tuple[np.ndarray, dict[tuple[int, int], list[int]]]:
    """Every observation's COLMAP pixel `[M, 2]` (grid + 0.5) and the fine stage's groups: {(reference image,
    other image): rows of the other image's observations whose track has its reference node in that image}."""
    obs_point, obs_image, obs_kp = (np.asarray(a, np.int64) for a in (obs_point, obs_image, obs_kp))
    xy = np.stack([np.asarray(keypoints[i][k], np.float64) for i, k in zip(obs_image, obs_kp, strict=True)]) + 0.5 \
        if len(obs_point) else np.zeros((0, 2))
    ref_of_row = ref_row[obs_point]
    groups: dict[tuple[int, int], list[int]] = {}
    for r in np.nonzero(ref_of_row != np.arange(len(obs_point)))[0].tolist():
        groups.setdefault((int(obs_image[ref_of_row[r]]), int(obs_image[r])), []).append(r)
    return xy, groups


def fine_match_tracks(loftr, maps: tuple[np.ndarray, np.ndarray], keypoints: list[np.ndarray], obs_point, obs_image, obs_kp,
                      ref_row: np.ndarray, *, buckets: tuple[int, ...] = (256, 1024),
                      progress: Callable[[int], None] | None = None) -> np.ndarray:
    """The fine-matched pixel of every non-reference observation `[M, 2]` (reference rows: their own pixel).

    Each observation's keypoint (COLMAP's pixel, grid + 0.5) moves around its track's reference keypoint by
    LoFTR's refine mode (window 9), from `maps`, every image's backbone maps computed once
    (`sfm.features.backbone_maps`; the reference recomputes both images' maps per (reference image, other
    image) group). All observations of all image pairs go through `LoFTR.refine_stacked` together, in chunks
    of `max(buckets)` rows, the last one padded to the smallest bucket that holds it, so a new object reuses
    the compiled programs. `progress(k)` is told each chunk's k observations.
    """
    import jax.numpy as jnp
    from onepose_jax.nets.jitted import bind

    xy, _ = track_groups(keypoints, obs_point, obs_image, obs_kp, ref_row)
    target = xy.copy()
    ref_of_row = ref_row[np.asarray(obs_point, np.int64)]
    rows = np.nonzero(ref_of_row != np.arange(len(ref_of_row)))[0]  # the non-reference observations
    if not len(rows):
        return target
    obs_image = np.asarray(obs_image, np.int64)
    ref_of_row = ref_of_row[rows]
    loftr.eval()
    run = bind(_refine_stacked, loftr, ("grid_hw",))
    coarse, fine = maps
    grid_hw = tuple(int(n) for n in coarse.shape[1:3])
    fine_dev = jnp.asarray(fine)
    chunk_size = max(buckets)
    for start in range(0, len(rows), chunk_size):
        chunk = slice(start, min(start + chunk_size, len(rows)))
        n = chunk.stop - chunk.start
        m = bucket(n, buckets)
        i0, i1 = np.zeros(m, np.int32), np.zeros(m, np.int32)
        k0, k1 = np.zeros((m, 2), np.float32), np.zeros((m, 2), np.float32)
        i0[:n], k0[:n] = obs_image[ref_of_row[chunk]], xy[ref_of_row[chunk]]
        i1[:n], k1[:n] = obs_image[rows[chunk]], xy[rows[chunk]]
        out = run(fine_dev, jnp.asarray(i0), jnp.asarray(k0), jnp.asarray(i1), jnp.asarray(k1), grid_hw=grid_hw)
        target[rows[chunk]] = np.asarray(out[:n], np.float64)
        if progress is not None:
            progress(n)
    return target


def refine_depths(points: np.ndarray, K: np.ndarray, T_cam_obj: np.ndarray, obs_point, obs_image, obs_xy_ref: np.ndarray,
                  target_xy: np.ndarray, ref_row: np.ndarray, config: DepthSolveConfig | None = None
                  ) -> tuple[np.ndarray, DepthSolution]:
    """The depth-only solve of every track and the refined points `[P, 3]` (object frame).

    obs_xy_ref [M, 2]: each observation's COLMAP pixel (the reference rows' pixels anchor the rays); target_xy
    [M, 2]: the fine-matched pixels of the other rows. The starting depth is the COLMAP point's z in the
    reference camera. Tracks whose solve did not converge keep their last iterate (status in the solution).
    """
    if len(points) == 0:
        empty = np.zeros(0)
        return np.zeros((0, 3)), DepthSolution(empty, np.zeros(0, np.int32), empty, empty)
    tracks = depth_tracks(points, K, T_cam_obj, obs_point, obs_image, obs_xy_ref, target_xy, ref_row)
    sol = solve_depths(tracks, DepthSolveConfig() if config is None else config)
    # numpy in, float64 numpy out (`ops.geometry` serves both)
    return point_on_ray(tracks.ref_xy, tracks.K_ref, tracks.T_ref, sol.depth), sol


def depth_tracks(points: np.ndarray, K: np.ndarray, T_cam_obj: np.ndarray, obs_point, obs_image, obs_xy_ref: np.ndarray,
                 target_xy: np.ndarray, ref_row: np.ndarray) -> Tracks:
    """The depth solve's input (`sfm.depth_solve.Tracks`, float64, one row per point) from the observations
    (see `refine_depths`)."""
    from onepose_jax.ops.geometry import transform_points

    obs_point, obs_image = np.asarray(obs_point, np.int64), np.asarray(obs_image, np.int64)
    n = len(points)
    lengths = np.bincount(obs_point, minlength=n)
    j = max(int(lengths.max()) - 1, 1)
    tgt = np.zeros((n, j, 2))
    Ks = np.broadcast_to(np.eye(3), (n, j, 3, 3)).copy()
    Ts = np.broadcast_to(np.eye(4), (n, j, 4, 4)).copy()
    valid = np.zeros((n, j), bool)
    fill = np.zeros(n, np.int64)
    for r in np.nonzero(ref_row[obs_point] != np.arange(len(obs_point)))[0].tolist():
        p = obs_point[r]
        c = fill[p]
        tgt[p, c], Ks[p, c], Ts[p, c], valid[p, c] = target_xy[r], K[obs_image[r]], T_cam_obj[obs_image[r]], True
        fill[p] += 1
    ref_img = obs_image[ref_row]
    z0 = transform_points(T_cam_obj[ref_img], points[:, None, :])[:, 0, 2]
    return Tracks(obs_xy_ref[ref_row], K[ref_img], T_cam_obj[ref_img], tgt, Ks, Ts, valid, z0)


def reproject_observations(points: np.ndarray, K: np.ndarray, T_cam_obj: np.ndarray, obs_point, obs_image) -> np.ndarray:
    """Every observation's pixel `[M, 2]`: the reprojection of its point, with the reference's 1e-4 guard."""
    from onepose_jax.ops.geometry import project, transform_points

    obs_point, obs_image = np.asarray(obs_point, np.int64), np.asarray(obs_image, np.int64)
    cam = transform_points(T_cam_obj[obs_image], points[obs_point][:, None, :])
    uv, _ = project(K[obs_image], cam, z_eps=1e-4)
    return uv[:, 0]
