"""Pairs from poses: which views of a capture to match, chosen from their known camera poses.

`pairs_by_rotation` (`ops.geometry`, used here and by `data.view_pairs`) selects every ordered pair of frames whose relative rotation lies in a range (the 2D-2D
training and evaluation pairs); the SfM's covisibility pairs of SPEC 2.1 (`covis_from_pose`) belong here too.
Poses are `T_cam_obj` `[N, 4, 4]` (object -> camera); angles come from `ops.geometry.rotation_error_deg`.
"""

from __future__ import annotations

import numpy as np
from jaxtyping import Float, Int
from onepose_jax.ops.geometry import pairs_by_rotation, relative_rotation_deg

__all__ = ["covis_from_pose", "pairs_by_rotation", "relative_rotation_deg"]


def covis_from_pose(
    T_cam_obj: Float[np.ndarray, "N 4 4"],
    sequence: Int[np.ndarray, " N"] | None = None,
    covis_num: int = 10,
    min_rotation: float = 10.0,
    *,
    every_neighbour: bool = False,
) -> Int[np.ndarray, "P 2"]:
    """The SfM's covisibility pairs from known poses (SPEC 2.1, the reference's `covis_from_pose`).

    Camera centres `C = -R^T t`; `dist` the distance between centres; a pair needs a relative rotation above
    `min_rotation` degrees. For each image i and each sequence s (`sequence[i]`, default: one sequence), with
    `k = covis_num // n_sequences`: the candidates are positions `0, 2, 4, ..` (`[:k:2]`) of numpy's
    **unsorted** `argpartition` of the distances to that sequence's images at `2k` (the reference's choice:
    not the k nearest), then sorted by distance and kept when valid. A sequence with at most `2k` images
    makes `argpartition` fail in the reference, which then takes every image of the sequence (its except
    branch); the same happens here. `every_neighbour=True` (for short captures) takes the k nearest valid
    images instead, sorted by distance. Returns ordered pairs `(i, j)` `[P, 2]` in the reference's order
    (both directions may appear).
    """
    T = np.asarray(T_cam_obj, np.float64)
    n = T.shape[0]
    seq = np.zeros(n, np.int64) if sequence is None else np.asarray(sequence, np.int64)
    if seq.shape != (n,):
        raise ValueError(f"sequence must give one id per pose ({n}), got shape {seq.shape}")
    if covis_num < 1:
        raise ValueError(f"covis_num must be >= 1, got {covis_num}")
    centres = -np.einsum("nji,nj->ni", T[:, :3, :3], T[:, :3, 3])
    dist = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
    valid = relative_rotation_deg(T) > min_rotation
    np.fill_diagonal(valid, False)
    dist = np.where(valid, dist, np.inf)
    seq_ids = list(dict.fromkeys(seq.tolist()))  # in order of first appearance, as the reference's dict
    k = covis_num // len(seq_ids)
    pairs = []
    for i in range(n):
        for s in seq_ids:
            ids = np.nonzero(seq == s)[0]
            d = dist[i, ids]
            if every_neighbour:
                idx = ids[np.argsort(d, kind="stable")[:k]]
            elif 2 * k < len(ids):
                idx = ids[np.argpartition(d, 2 * k)[:k:2]]
            else:
                idx = ids[np.argpartition(d, len(ids) - 1)]
            idx = idx[np.argsort(dist[i, idx], kind="stable")]
            pairs += [(i, int(j)) for j in idx[valid[i, idx]]]
    return np.asarray(pairs, np.int64).reshape(-1, 2)
