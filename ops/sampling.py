"""Sampling backbone features at image keypoints, as the reference SfM does (SPEC 2.4, quirk 10.8).

The reference normalises pixel keypoints with `grid = 2 * x / (W_img - 1) - 1` (no half-pixel shift) and
calls `F.grid_sample(align_corners=True)` with zero padding, so a keypoint at image pixel x reads the map
at `x * (w - 1) / (W_img - 1)`: `mode='nearest'` for the 1/8 coarse map, bilinear for the 1/2 fine map.
Both functions take one map `[h, w, C]` (NHWC without batch; vmap for batches) and keypoints `[M, 2]`
as (x, y) = (column, row) in pixels of the input image of size `image_hw = (H_img, W_img)`.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float


def _check_inputs(feat: Array | np.ndarray, pts: Array | np.ndarray, image_hw: tuple[int, int]) -> None:
    if feat.ndim != 3:
        raise ValueError(
            f"feat must have shape [h, w, C] (one map; vmap for batches), got {list(feat.shape)}"
        )
    if pts.ndim != 2 or pts.shape[-1] != 2:
        raise ValueError(f"pts must have shape [M, 2] (x, y pixels), got {list(pts.shape)}")
    if len(image_hw) != 2 or any(int(s) < 2 for s in image_hw):
        raise ValueError(f"image_hw must be (H_img, W_img) with both >= 2 pixels, got {tuple(image_hw)}")


def _source_coords(
    pts: Array | np.ndarray, image_hw: tuple[int, int], h: int, w: int, dtype
) -> tuple[Array, Array]:
    """Map pixel keypoints to continuous map coordinates with the reference's float32 operations."""
    img_h, img_w = (int(s) for s in image_hw)
    p = pts.astype(dtype)
    # Each step must round to float32 in the reference's order. With literal constants XLA folds the chain
    # (drops `- 0.5 + 0.5` and `* 2 - 1 + 1`, turns `/ (W-1)` into a reciprocal multiply), which moves
    # near-half-cell points across the rounding boundary of mode='nearest'. So every constant is made
    # data-dependent: `where(p == p, c, 1)` equals c except at NaN points, whose result is NaN either way.
    real = p == p

    def opaque(value):
        return jnp.where(real, jnp.asarray(value, dtype), jnp.asarray(1, dtype))

    size_img = jnp.asarray([img_w - 1, img_h - 1], dtype)
    size_map = jnp.asarray([w - 1, h - 1], dtype)
    # coord_normalization(scale=1) in the reference: (p - 1/2 + 0.5) / (size - 1) * 2 - 1.
    g = ((p - opaque(0.5)) + opaque(0.5)) / opaque(size_img) * 2 - opaque(1)
    # grid_sample's align_corners=True unnormalisation: ((g + 1) / 2) * (size - 1).
    i = (g + opaque(1)) / 2 * opaque(size_map)
    ix, iy = i[:, 0], i[:, 1]
    return ix, iy


def _read(feat: Array | np.ndarray, iy: Array, ix: Array) -> Array:
    """feat[iy, ix] for integer coordinates, zeros where they fall outside the map (zero padding)."""
    h, w = feat.shape[0], feat.shape[1]
    inside = (ix >= 0) & (ix <= w - 1) & (iy >= 0) & (iy <= h - 1)
    yi = jnp.clip(iy, 0, h - 1).astype(jnp.int32)
    xi = jnp.clip(ix, 0, w - 1).astype(jnp.int32)
    return jnp.where(inside[:, None], feat[yi, xi], jnp.zeros((), feat.dtype))


@functools.partial(jax.jit, inline=True, static_argnames=('image_hw',))
def sample_nearest(
    feat: Float[ArrayLike, "h w C"], pts: Float[ArrayLike, "M 2"], image_hw: tuple[int, int]
) -> Float[Array, "M C"]:
    """Nearest-cell features: `grid_sample(mode='nearest', align_corners=True)` (quirk 10.8).

    Cell `rint(x (w - 1) / (W_img - 1))` with round half to even (not `floor(x / 8)`); keypoints whose cell
    falls outside the map give zeros. Args: feat `[h, w, C]`, pts `[M, 2]` (x, y) image pixels, image_hw
    static (H_img, W_img). Returns `[M, C]`.
    """
    _check_inputs(feat, pts, image_hw)
    ix, iy = _source_coords(
        pts, image_hw, feat.shape[0], feat.shape[1], jnp.result_type(pts.dtype, feat.dtype)
    )
    # jnp.round rounds half to even, as std::nearbyint in torch's kernel.
    return _read(feat, jnp.round(iy), jnp.round(ix))


@functools.partial(jax.jit, inline=True, static_argnames=('image_hw',))
def sample_bilinear(
    feat: Float[ArrayLike, "h w C"], pts: Float[ArrayLike, "M 2"], image_hw: tuple[int, int]
) -> Float[Array, "M C"]:
    """Bilinear features: `grid_sample(mode='bilinear', align_corners=True)`, zero padding.

    Reads the map at `(x (w - 1) / (W_img - 1), y (h - 1) / (H_img - 1))`; corners outside the map count as
    zeros. Args: feat `[h, w, C]`, pts `[M, 2]` (x, y) image pixels, image_hw static (H_img, W_img).
    Returns `[M, C]`.
    """
    _check_inputs(feat, pts, image_hw)
    dtype = jnp.result_type(pts.dtype, feat.dtype)
    ix, iy = _source_coords(pts, image_hw, feat.shape[0], feat.shape[1], dtype)
    x0, y0 = jnp.floor(ix), jnp.floor(iy)
    x1, y1 = x0 + 1, y0 + 1
    # Corner weights in torch's form (each the area of the opposite sub-rectangle).
    w_nw = (x1 - ix) * (y1 - iy)
    w_ne = (ix - x0) * (y1 - iy)
    w_sw = (x1 - ix) * (iy - y0)
    w_se = (ix - x0) * (iy - y0)
    feat = feat.astype(dtype)
    return (
        _read(feat, y0, x0) * w_nw[:, None]
        + _read(feat, y0, x1) * w_ne[:, None]
        + _read(feat, y1, x0) * w_sw[:, None]
        + _read(feat, y1, x1) * w_se[:, None]
    )
