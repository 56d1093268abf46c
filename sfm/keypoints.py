"""Repeatable keypoints from coarse matches (SPEC 2.2): grid points grouped per image.

Coarse matches land on the 8-px grid, so the same cell matched in several pairs gives exactly the same pixel.
Per image, every matched position (cast to int, as the reference does) becomes one keypoint; its score is the
**sum** of the confidences of its matches; keypoints are ordered by score, descending (ties in the order of
`np.unique`, lexicographic in (x, y), which the reference's stable sort keeps). Each pair's matches become index
pairs into those keypoint lists.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def group_keypoints(
    num_images: int,
    pairs: np.ndarray,
    matches: Sequence[np.ndarray],
) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """Keypoints of every image and each pair's matches as indices.

    pairs [P, 2]: (image i, image j); matches[p] [M_p, 5]: x_i, y_i, x_j, y_j, confidence of pair p. Returns
    (keypoints [K_i, 2] int64 per image, scores [K_i] per image, index matches [M_p, 2] int64 per pair).
    """
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    if len(matches) != len(pairs):
        raise ValueError(f"{len(matches)} match arrays for {len(pairs)} pairs")
    per_image: list[list[np.ndarray]] = [[] for _ in range(num_images)]
    for (i, j), m in zip(pairs, matches, strict=True):
        m = np.asarray(m, np.float64).reshape(-1, 5)
        per_image[i].append(np.c_[m[:, 0:2].astype(np.int64), m[:, 4]])
        per_image[j].append(np.c_[m[:, 2:4].astype(np.int64), m[:, 4]])
    keypoints, scores, lookup = [], [], []
    for rows in per_image:
        rows_ = np.concatenate(rows) if rows else np.zeros((0, 3))
        xy = rows_[:, :2].astype(np.int64)
        uniq, group = np.unique(xy, axis=0, return_inverse=True)
        total = np.bincount(group.reshape(-1), weights=rows_[:, 2], minlength=len(uniq))
        order = np.argsort(-total, kind="stable")
        keypoints.append(uniq[order])
        scores.append(total[order])
        rank = np.empty(len(order), np.int64)
        rank[order] = np.arange(len(order))
        lookup.append({tuple(p): int(r) for p, r in zip(uniq.tolist(), rank.tolist(), strict=True)})
    index_matches = []
    for (i, j), m in zip(pairs, matches, strict=True):
        m = np.asarray(m, np.float64).reshape(-1, 5)
        a = [lookup[i][tuple(p)] for p in m[:, 0:2].astype(np.int64).tolist()]
        b = [lookup[j][tuple(p)] for p in m[:, 2:4].astype(np.int64).tolist()]
        index_matches.append(np.stack([np.asarray(a, np.int64), np.asarray(b, np.int64)], 1).reshape(-1, 2))
    return keypoints, scores, index_matches
