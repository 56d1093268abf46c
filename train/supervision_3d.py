"""Ground truth of the OnePose++ 2D-3D matcher: which query cell each 3D point falls in (SPEC 3).

The reference (`OnePosePlus_dataset.py` + `utils/fine_supervision.py`) projects the SfM points observed by the
query image with its GT pose and `intrin_ba`: `p = K (R X + t)`, `p = p[:2] / (p[2] + 1e-6)`; the coarse cell
is `round(p / 8)`, points whose rounded cell corner `8 * round(p / 8)` leaves `[0, W-1] x [0, H-1]` are
dropped, and where several points share a cell only the first (lowest index) keeps it. `conf_matrix_gt[n, j]`
is 1 for point n and its cell `j = round(y/8) * W_c + round(x/8)`; the fine target of that match is
`(p - 8 * (j % W_c, j // W_c)) / fine_stride / (window // 2)` (`/2/2` for the 5x5 window).

Static shapes: N points (padded, `valid3d`) and L = H_c * W_c cells; the "first point per cell" rule is a
scatter-min over cells (the reference's `np.unique(..., return_index=True)` on the rounded coordinates).
Written for one query; `jax.vmap` batches it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int
from onepose_jax.ops.geometry import project, transform_points


@dataclass(frozen=True)
class Supervision3DConfig:
    """coarse_stride / fine_stride: pixels per coarse cell / fine pixel (8, 2); fine_window: the fine window
    side (5 in OnePose++); z_eps: the reference's `+ 1e-6` in the projection's denominator."""

    coarse_stride: int = 8
    fine_stride: int = 2
    fine_window: int = 5
    z_eps: float = 1e-6


ONEPOSE_PLUS = Supervision3DConfig()


class Supervision3D(NamedTuple):
    """2D-3D GT of one query (N points, L = H_c * W_c cells).

    conf_matrix_gt [N, L] bool; matched [N]: point n has a GT cell, j_ids_gt[n] (0 where unmatched);
    kpts2d [N, 2] the projections p (pixels, x, y); expec_f_gt [N, 2] the fine target of (n, j_ids_gt[n])
    in window-normalised units (a matched point is at most stride/2 px from its cell corner, so
    |.|_inf <= (stride / 2) / fine_stride / (window // 2), = 1 for OnePose++'s 8 / 2 / 5); 0 where unmatched.
    """

    conf_matrix_gt: Bool[Array, "N L"]
    matched: Bool[Array, " N"]
    j_ids_gt: Int[Array, " N"]
    kpts2d: Float[Array, "N 2"]
    expec_f_gt: Float[Array, "N 2"]


def supervision_3d(
    keypoints3d: Float[Array, "N 3"],
    K: Float[Array, "3 3"],
    T_cam_obj: Float[Array, "4 4"],
    image_hw: tuple[int, int],
    *,
    valid3d: Bool[Array, " N"] | None = None,
    observed: Bool[Array, " N"] | None = None,
    config: Supervision3DConfig = ONEPOSE_PLUS,
) -> Supervision3D:
    """2D-3D ground truth: project object-frame points [N, 3] with the query's K [3, 3] (`intrin_ba`) and pose
    T_cam_obj [4, 4] into an image of `image_hw` = (H, W) and assign each to its coarse cell (SPEC 3).

    K may be a warped query's `H K` (a homography after the projection). valid3d [N]: real (not padded) points. observed [N]: the image's 2D-3D assignment (the reference only
    projects the points SfM saw in this image; without it every point counts as observed). Points at or
    behind the camera never match (the reference's observed points are always in front).
    """
    keypoints3d = jnp.asarray(keypoints3d)
    if keypoints3d.ndim != 2 or keypoints3d.shape[-1] != 3:
        raise ValueError(f"keypoints3d must be [N, 3] object-frame points, got {tuple(keypoints3d.shape)}")
    if jnp.shape(K) != (3, 3):
        raise ValueError(f"K must be 3x3 intrinsics, got shape {jnp.shape(K)}")
    if jnp.shape(T_cam_obj) != (4, 4):
        raise ValueError(f"T_cam_obj must be a 4x4 object-to-camera transform, got shape {jnp.shape(T_cam_obj)}")
    n = keypoints3d.shape[0]
    for name, m in (("valid3d", valid3d), ("observed", observed)):
        if m is not None and jnp.shape(m) != (n,):
            raise ValueError(f"{name} must have shape [{n}] (one flag per point), got {jnp.shape(m)}")
    s = config.coarse_stride
    h, w = int(image_hw[0]), int(image_hw[1])
    h_c, w_c = h // s, w // s
    if h_c < 1 or w_c < 1:
        raise ValueError(f"image {image_hw} is smaller than one coarse cell of stride {s}")
    dtype = jnp.result_type(keypoints3d.dtype, jnp.float32)
    pts_cam = transform_points(jnp.asarray(T_cam_obj, dtype), keypoints3d.astype(dtype))
    K = jnp.asarray(K, dtype)
    kpts2d, z = project(K, pts_cam, z_eps=config.z_eps)

    # in front of the camera and, for a K that includes a homography (a warped query, H K), on the image's
    # side of its horizon (the last row of K is (0, 0, 1) otherwise, and this is z > 0 again)
    ok = (z > 0) & (pts_cam @ K[2] > 0)
    if valid3d is not None:
        ok = ok & jnp.asarray(valid3d, bool)
    if observed is not None:
        ok = ok & jnp.asarray(observed, bool)
    finite = jnp.all(jnp.isfinite(kpts2d), axis=-1)
    safe = jnp.where(finite[:, None], kpts2d, -1.0)
    cell = jnp.round(safe / s)  # half to even, as np.round
    corner = cell * s
    # the reference drops points whose rounded corner leaves [0, W-1] x [0, H-1]
    inside = (corner[:, 0] >= 0) & (corner[:, 0] <= w - 1) & (corner[:, 1] >= 0) & (corner[:, 1] <= h - 1)
    ok = ok & finite & inside
    col = jnp.clip(cell[:, 0], 0, w_c - 1).astype(jnp.int32)
    row = jnp.clip(cell[:, 1], 0, h_c - 1).astype(jnp.int32)
    j = row * w_c + col

    # first (lowest-index) point per cell: scatter-min of the point indices over cells
    idx = jnp.arange(n, dtype=jnp.int32)
    first = jnp.full((h_c * w_c,), n, jnp.int32).at[jnp.where(ok, j, 0)].min(jnp.where(ok, idx, n))
    matched = ok & (first[j] == idx)
    j_ids_gt = jnp.where(matched, j, 0)
    conf_matrix_gt = matched[:, None] & (j_ids_gt[:, None] == jnp.arange(h_c * w_c, dtype=jnp.int32)[None, :])

    grid = (s * jnp.stack([j_ids_gt % w_c, j_ids_gt // w_c], -1)).astype(dtype)
    expec_f_gt = (kpts2d - grid) / config.fine_stride / (config.fine_window // 2)
    expec_f_gt = jnp.where(matched[:, None], expec_f_gt, jnp.zeros_like(expec_f_gt))
    return Supervision3D(conf_matrix_gt, matched, j_ids_gt, kpts2d, expec_f_gt)
