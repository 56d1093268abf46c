"""A pose loss back-propagated into the 2D-3D matcher (docs/differentiable.md).

For fixed 2D-3D correspondences (which object point matches which query cell: from the matcher's own coarse
matches, or from ground truth), the matcher's fine stage places each query keypoint inside its cell; the pose
refined on those keypoints (`ops.pnp.refine_pose`, implicit differentiation) is then a differentiable function
of the matcher's parameters, and so is any loss on the pose. `matcher_pose_loss` is that function;
`jax.grad` / `nnx.grad` of it gives the gradient of a pose error with respect to the backbone's fine layers and
the fine transformer. The coarse matching itself (thresholds, mutual nearest neighbours) is discrete and takes
no gradient.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int
from onepose_jax.nets.coarse_head import cell_corners
from onepose_jax.ops.pnp import RefineConfig, refine_pose


def fine_keypoints(matcher, image: Float[Array, "B H W 1"], desc3d_fine: Float[Array, "B N Cf"],
                   i_ids: Int[Array, "B K"], j_ids: Int[Array, "B K"]) -> Float[Array, "B K 2"]:
    """The matcher's fine query keypoints (x, y pixels) at fixed matches (i_ids: point, j_ids: coarse cell),
    as `OnePosePlusMatcher.__call__` computes `mkpts_query_f`: the cell's corner plus the fine expectation."""
    coarse_map, fine_map = matcher.features(image)
    _, hc, wc, _ = coarse_map.shape
    img_h, hf = image.shape[1], fine_map.shape[1]
    expec = matcher.fine(fine_map, desc3d_fine, i_ids, j_ids, wc)
    offset = expec[..., :2] * jnp.float32((matcher.config.fine_window_size // 2) * (img_h / hf))
    return cell_corners(j_ids, wc, img_h / hc) + offset


def pose_loss(T: Float[Array, "4 4"], T_gt: Float[Array, "4 4"], metres_per_unit: float = 0.01) -> Array:
    """Squared pose error: ||R - R_gt||_F^2 (about the squared angle in radians, times 2) plus the squared
    translation error in units of `metres_per_unit` (default centimetres)."""
    dR = T[:3, :3] - T_gt[:3, :3]
    dt = (T[:3, 3] - T_gt[:3, 3]) / metres_per_unit
    return jnp.sum(dR * dR) + jnp.sum(dt * dt)


def matcher_pose_loss(matcher, image: Float[Array, "1 H W 1"], points3d: Float[Array, "1 N 3"],
                      desc3d_fine: Float[Array, "1 N Cf"], i_ids: Int[Array, "1 K"], j_ids: Int[Array, "1 K"],
                      valid: Bool[Array, "1 K"], K: Float[Array, "3 3"], T0: Float[Array, "4 4"],
                      T_gt: Float[Array, "4 4"], config: RefineConfig | None = None) -> Array:
    """`pose_loss` of the pose refined (from T0) on the matcher's fine keypoints at the fixed matches of one
    query; differentiable in the matcher's parameters (and in points3d, K)."""
    kp = fine_keypoints(matcher, image, desc3d_fine, i_ids, j_ids)[0]
    X = points3d[0][i_ids[0]]
    T, _ = refine_pose(T0, X, kp, K, valid[0], RefineConfig() if config is None else config)
    return pose_loss(T, T_gt)
