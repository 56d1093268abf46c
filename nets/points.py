"""Point-cloud padding to size buckets, so a new object reuses a compiled matcher (docs/architecture.md, convention 2)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class PaddedPoints(NamedTuple):
    """One object's points padded to a bucket size P: keypoints3d [P, 3], desc3d_coarse [P, Cc],
    desc3d_fine [P, Cf] (zeros in padding), valid bool [P] (True = real point)."""

    keypoints3d: np.ndarray
    desc3d_coarse: np.ndarray
    desc3d_fine: np.ndarray
    valid: np.ndarray


def point_bucket(n: int, minimum: int = 64) -> int:
    """Smallest bucket >= max(n, minimum) from the sequence 2^k, 3 * 2^(k-1) (64, 96, 128, 192, 256, ...).

    Two buckets per octave keep the padding overhead under 50 % with few distinct compiled shapes.
    """
    if n < 0:
        raise ValueError(f"number of points must be >= 0, got {n}")
    target = max(int(n), int(minimum), 1)
    size = 1
    while True:
        if size >= target:
            return size
        if size >= 2 and size * 3 // 2 >= target:
            return size * 3 // 2
        size *= 2


def pad_points(keypoints3d, desc3d_coarse, desc3d_fine, size: int | None = None) -> PaddedPoints:
    """Pad one object's points [N, 3], [N, Cc], [N, Cf] to `size` (default `point_bucket(N)`) along axis 0.

    Raise ValueError on inconsistent N or when size < N. Add a leading batch axis before calling the matcher.
    """
    kp = np.asarray(keypoints3d, np.float32)
    dc = np.asarray(desc3d_coarse, np.float32)
    df = np.asarray(desc3d_fine, np.float32)
    if kp.ndim != 2 or kp.shape[1] != 3:
        raise ValueError(f"keypoints3d must be [N, 3], got {kp.shape}")
    n = kp.shape[0]
    for name, x in (("desc3d_coarse", dc), ("desc3d_fine", df)):
        if x.ndim != 2 or x.shape[0] != n:
            raise ValueError(f"{name} must be [N, C] with N = {n} (as keypoints3d), got {x.shape}")
    size = point_bucket(n) if size is None else int(size)
    if size < n:
        raise ValueError(f"pad size {size} is smaller than the number of points {n}")

    def pad(x):
        return np.concatenate([x, np.zeros((size - n, x.shape[1]), x.dtype)], axis=0)

    valid = np.zeros(size, bool)
    valid[:n] = True
    return PaddedPoints(pad(kp), pad(dc), pad(df), valid)
