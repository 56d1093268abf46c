"""Pairs from poses: which views of a capture to match, chosen from their known camera poses.

`pairs_by_rotation` selects every ordered pair of frames whose relative rotation lies in a range (the 2D-2D
training and evaluation pairs); the SfM's covisibility pairs of SPEC 2.1 (`covis_from_pose`) belong here too.
Poses are `T_cam_obj` `[N, 4, 4]` (object -> camera); angles come from `ops.geometry.rotation_error_deg`.
"""

from __future__ import annotations

import numpy as np
from jaxtyping import Float, Int
from onepose_jax.ops.geometry import rotation_error_deg


def relative_rotation_deg(T_cam_obj: Float[np.ndarray, "N 4 4"]) -> Float[np.ndarray, "N N"]:
    """Relative rotation angle in degrees between every two poses `[N, N]` (symmetric, zero diagonal)."""
    T = np.asarray(T_cam_obj, np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"T_cam_obj must be poses [N, 4, 4], got shape {T.shape}")
    return rotation_error_deg(T[:, None, :3, :3], T[None, :, :3, :3])


def pairs_by_rotation(T_cam_obj: Float[np.ndarray, "N 4 4"], min_deg: float, max_deg: float
                      ) -> Int[np.ndarray, "P 2"]:
    """Ordered frame pairs `(i, j)`, `i != j`, whose relative rotation lies in `[min_deg, max_deg]`, `[P, 2]`
    in row-major order of `(i, j)` (both directions of a pair are listed)."""
    if not 0 <= min_deg <= max_deg <= 180:
        raise ValueError(f"need 0 <= min_deg <= max_deg <= 180, got {min_deg}, {max_deg}")
    ang = relative_rotation_deg(T_cam_obj)
    ok = (ang >= min_deg) & (ang <= max_deg)
    np.fill_diagonal(ok, False)
    i, j = np.nonzero(ok)
    return np.stack([i, j], 1).astype(np.int64)
