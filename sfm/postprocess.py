"""Post-processing of a triangulated cloud (SPEC 2.5): box filter, track-length filter, the 1 mm merge."""

from __future__ import annotations

import numpy as np


def track_length_threshold(lengths: np.ndarray, max_points: int = 15000) -> int:
    """The reference's `get_tkl`: thr = min(N, max_points); the smallest distinct track length L with
    #points(length > L) <= thr. Points with length >= L are kept (so all of them when N <= max_points)."""
    lengths = np.asarray(lengths, np.int64)
    if lengths.size == 0:
        return 0
    thr = min(len(lengths), max_points)
    values, counts = np.unique(lengths, return_counts=True)
    left = len(lengths)
    for v, c in zip(values.tolist(), counts.tolist(), strict=True):
        left -= c
        if left <= thr:
            return int(v)
    return int(values[-1])


def merge_close(points: np.ndarray, dist: float = 1e-3) -> list[np.ndarray]:
    """Groups of points to merge (the reference's `filter_points.merge`): in index order, point j with every
    point closer than `dist` (itself included) forms a group, unless one of them is already in a group, in
    which case point j is dropped (the reference's rule). Returns the groups as index arrays; the merged point
    is the mean of its group."""
    from scipy.spatial import cKDTree

    points = np.asarray(points, np.float64)
    if len(points) == 0:
        return []
    tree = cKDTree(points)
    taken = np.zeros(len(points), bool)
    groups = []
    for j in range(len(points)):
        near = np.asarray(tree.query_ball_point(points[j], np.nextafter(dist, 0)), np.int64)
        near = near[np.linalg.norm(points[near] - points[j], axis=1) < dist]
        near.sort()
        if taken[near].any():
            continue
        taken[near] = True
        groups.append(near)
    return groups
