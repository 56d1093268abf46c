"""Ground-truth correspondences for training LoFTR on two views with depth (rendered captures).

LoFTR's recipe (`LoFTR:src/loftr/utils/supervision.py` `spvs_coarse`/`spvs_fine`, `geometry.py` `warp_kpts`):
the coarse grid points of each image, the cell corners `stride * (col, row)` (no +0.5; SPEC 10.7), are warped
into the other image with the depth of their own view; cell i of image 0 and cell j of image 1 are a GT match
when j is the nearest cell of i's warp *and* i is the nearest cell of j's warp (loop-back check both ways).
The fine target of a coarse match (i, j) is the offset of i's warp from j's grid point, in units of the fine
window's radius. Everything here is written for one pair with static shapes: `jax.jit` and `jax.vmap` apply.

Coordinates are pixels `(x, y)`; cell index `i = row * w_c + col` (row-major, as the coarse feature map).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, NamedTuple

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int
from onepose_jax.ops.geometry import grid_index, invert, relative_pose, warp_with_depth


@dataclass(frozen=True)
class SupervisionConfig:
    """How GT correspondences are built.

    `apply_warp_mask=True` (default) drops grid points whose warp is invalid: no depth at the source pixel
    (depth 0), behind the camera, outside `0 < x < W-1, 0 < y < H-1` of the other view, or occluded there
    (relative depth error against the other depth map >= `depth_consistency_thr`, LoFTR's 0.2; `None` skips
    that check). LoFTR's own `spvs_coarse` computes this mask but discards it (its comment: the depth check
    worked worse for them), so invalid points fall on cell 0 and only the loop-back check and ignoring row 0
    filter them: `LOFTR_REFERENCE` reproduces that exactly (`apply_warp_mask=False, ignore_first_cell=True`).
    `z_eps` is LoFTR's `/(z + 1e-4)` in the projection. `warped_depth_lookup`: the other view's depth is read
    at the truncated (`floor`, LoFTR's `.long()`) or the rounded pixel of the warped point.
    """

    coarse_stride: int = 8
    fine_stride: int = 2
    fine_window: int = 5
    depth_consistency_thr: float | None = 0.2
    apply_warp_mask: bool = True
    ignore_first_cell: bool = False
    z_eps: float = 1e-4
    warped_depth_lookup: Literal["floor", "round"] = "floor"


DEFAULT = SupervisionConfig()  # official LoFTR sizes (5x5 fine window), occlusion-aware
SFM_LOFTR = SupervisionConfig(fine_window=9)  # OnePose++'s SfM LoFTR (LoFTR_wsize9, SPEC 2.0)
LOFTR_REFERENCE = SupervisionConfig(apply_warp_mask=False, ignore_first_cell=True)  # LoFTR's code as is


class CoarseSupervision(NamedTuple):
    """Coarse GT of one pair (`L0 = h0_c * w0_c`, `L1 = h1_c * w1_c` coarse cells).

    `conf_matrix_gt` `[L0, L1]` bool; `matched0` `[L0]`: cell i has a GT match, at cell `j_ids_gt[i]`
    (the nearest cell of i's warp, 0 where out of image), so LoFTR's `spv_i_ids, spv_j_ids` are
    `where(matched0)` and `j_ids_gt[where(matched0)]`. `w_kpts0` `[L0, 2]`: grid points of image 0 warped into
    image 1 (pixels, LoFTR `spv_w_pt0_i`), `valid0` `[L0]` their warp mask; `w_kpts1`, `valid1` the other way.
    """

    conf_matrix_gt: Bool[Array, "L0 L1"]
    matched0: Bool[Array, " L0"]
    j_ids_gt: Int[Array, " L0"]
    w_kpts0: Float[Array, "L0 2"]
    valid0: Bool[Array, " L0"]
    w_kpts1: Float[Array, "L1 2"]
    valid1: Bool[Array, " L1"]


def coarse_grid(hw: tuple[int, int], stride: int, dtype=jnp.float32) -> Float[Array, "L 2"]:
    """Pixel coordinates `stride * (col, row)` of the coarse cells of an `(H, W)` image, row-major `[L, 2]`."""
    h_c, w_c = hw[0] // stride, hw[1] // stride
    rows, cols = jnp.meshgrid(jnp.arange(h_c), jnp.arange(w_c), indexing="ij")
    return (stride * jnp.stack([cols.reshape(-1), rows.reshape(-1)], -1)).astype(dtype)


def _nearest_cell(w_kpts: Array, stride: int, hw_c: tuple[int, int]) -> tuple[Array, Array]:
    """Nearest coarse cell (rounded `w / stride`) of warped pixels; returns `(index, inside)`, index 0 outside."""
    h_c, w_c = hw_c
    col, row, inside = grid_index(w_kpts / stride, (h_c, w_c), "round")
    return jnp.where(inside, col + row * w_c, 0), inside


def coarse_supervision(
    depth0: Float[Array | np.ndarray, "H0 W0"],
    depth1: Float[Array | np.ndarray, "H1 W1"],
    K0: Float[Array | np.ndarray, "3 3"],
    K1: Float[Array | np.ndarray, "3 3"],
    T_cam0_obj: Float[Array | np.ndarray, "4 4"],
    T_cam1_obj: Float[Array | np.ndarray, "4 4"],
    *,
    image_hw0: tuple[int, int] | None = None,
    image_hw1: tuple[int, int] | None = None,
    config: SupervisionConfig = DEFAULT,
) -> CoarseSupervision:
    """Coarse GT matches between two views of an object from their depth maps and poses (LoFTR `spvs_coarse`).

    `depth0`/`depth1` `[H, W]` metres (0 = no depth), `K0`/`K1` `[3, 3]`, `T_cam*_obj` `[4, 4]` object ->
    camera. `image_hw*` give the image sizes `(H, W)` that define the coarse grids (`H // stride` x
    `W // stride`); by default the depth maps' sizes (their pixels index the depth; visibility is tested
    against the depth map's extent, as in LoFTR).
    """
    hw0 = tuple(depth0.shape) if image_hw0 is None else tuple(image_hw0)
    hw1 = tuple(depth1.shape) if image_hw1 is None else tuple(image_hw1)
    for name, K in (("K0", K0), ("K1", K1)):
        if jnp.shape(K) != (3, 3):
            raise ValueError(f"{name} must be 3x3 intrinsics, got shape {jnp.shape(K)}")
    for name, T in (("T_cam0_obj", T_cam0_obj), ("T_cam1_obj", T_cam1_obj)):
        if jnp.shape(T) != (4, 4):
            raise ValueError(f"{name} must be a 4x4 object-to-camera transform, got shape {jnp.shape(T)}")
    s = config.coarse_stride
    hw0_c, hw1_c = (hw0[0] // s, hw0[1] // s), (hw1[0] // s, hw1[1] // s)
    if min(hw0_c + hw1_c) < 1:
        raise ValueError(f"images {hw0} and {hw1} are smaller than one coarse cell of stride {s}")
    dtype = jnp.result_type(jnp.asarray(depth0).dtype, jnp.asarray(K0).dtype, jnp.float32)
    T_cam1_cam0 = relative_pose(jnp.asarray(T_cam1_obj, dtype), jnp.asarray(T_cam0_obj, dtype))
    T_cam0_cam1 = invert(T_cam1_cam0)
    # the one depth warp and occlusion rule (ops.geometry), with LoFTR's epsilon and truncated lookup
    warp = dict(rel_thr=config.depth_consistency_thr, z_eps=config.z_eps, lookup=config.warped_depth_lookup)
    depth0, depth1 = jnp.asarray(depth0), jnp.asarray(depth1)
    grid0, grid1 = coarse_grid(hw0, s, dtype), coarse_grid(hw1, s, dtype)
    w_kpts0, valid0 = warp_with_depth(grid0, depth0, K0, K1, T_cam1_cam0, depth1, **warp)
    w_kpts1, valid1 = warp_with_depth(grid1, depth1, K1, K0, T_cam0_cam1, depth0, **warp)

    nearest1, inside0 = _nearest_cell(w_kpts0, s, hw1_c)  # [L0] cell of image 1
    nearest0, inside1 = _nearest_cell(w_kpts1, s, hw0_c)  # [L1] cell of image 0
    L0, L1 = grid0.shape[0], grid1.shape[0]
    matched0 = nearest0[nearest1] == jnp.arange(L0)  # loop-back: i -> j -> i
    if config.apply_warp_mask:
        matched0 = matched0 & valid0 & inside0 & valid1[nearest1] & inside1[nearest1]
    if config.ignore_first_cell:
        matched0 = matched0.at[0].set(False)  # LoFTR: invalid points collapse onto cell 0
    conf_matrix_gt = matched0[:, None] & (nearest1[:, None] == jnp.arange(L1)[None, :])
    return CoarseSupervision(conf_matrix_gt, matched0, nearest1, w_kpts0, valid0, w_kpts1, valid1)


def fine_supervision(
    coarse: CoarseSupervision,
    i_ids: Int[Array, " M"],
    j_ids: Int[Array, " M"],
    image_hw1: tuple[int, int],
    *,
    match_valid: Bool[Array, " M"] | None = None,
    config: SupervisionConfig = DEFAULT,
) -> tuple[Float[Array, "M 2"], Bool[Array, " M"]]:
    """Fine GT offsets of coarse matches (LoFTR `spvs_fine`): `(w_kpts0[i] - stride * (col_j, row_j)) / fine_stride
    / (fine_window // 2)`, so a target inside the fine window has `|.|_inf <= 1`.

    `i_ids`/`j_ids` `[M]` cells of the (predicted or GT) coarse matches in images 0/1, `image_hw1` `(H, W)`
    of image 1 (its coarse width decodes `j`), `match_valid` `[M]` marks real matches of a padded list.
    Returns `expec_f_gt` `[M, 2]` (x, y) and `valid` `[M]` = `match_valid` and, with `apply_warp_mask`, the
    warp mask of cell i. Targets outside the window are left in place: the fine loss drops them.
    """
    i_ids, j_ids = jnp.asarray(i_ids), jnp.asarray(j_ids)
    if i_ids.ndim != 1 or j_ids.shape != i_ids.shape:
        raise ValueError(
            f"i_ids and j_ids must both have shape [M], got {tuple(i_ids.shape)}, {tuple(j_ids.shape)}"
        )
    s = config.coarse_stride
    w1_c = image_hw1[1] // s
    pt1 = (s * jnp.stack([j_ids % w1_c, j_ids // w1_c], -1)).astype(coarse.w_kpts0.dtype)
    radius = config.fine_window // 2
    expec_f_gt = (coarse.w_kpts0[i_ids] - pt1) / config.fine_stride / radius
    valid = jnp.ones(i_ids.shape, bool) if match_valid is None else jnp.asarray(match_valid)
    if valid.shape != i_ids.shape:
        raise ValueError(f"match_valid must have shape {tuple(i_ids.shape)}, got {tuple(valid.shape)}")
    if config.apply_warp_mask:
        valid = valid & coarse.valid0[i_ids]
    return expec_f_gt, valid
