"""Position encodings and point normalisation: the 2D sine table, the 3D keypoint normalisation, and the
per-point channel normalisation used inside the xyz MLP (SPEC 1.4, 1.5)."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float


def sine_position_encoding(
    d_model: int, h: int, w: int, *, temp_bug_fix: bool, dtype: jnp.dtype = jnp.float32
) -> Float[Array, "h w d_model"]:
    """LoFTR's 2D sine position table, cropped to an `h x w` grid (SPEC 1.4, quirk 10.1).

    Positions are 1-based (`x = col + 1`, `y = row + 1`, the reference's cumsum of ones). Channels
    `4k..4k+3` hold sin(x d_k), cos(x d_k), sin(y d_k), cos(y d_k) with
    `d_k = exp(2k * -ln(1e4) / (d_model // 2))` (temp_bug_fix=True) or the reference's buggy
    `exp(2k * ((-ln(1e4) / d_model) // 2))` (temp_bug_fix=False; the floor-division makes the factor -1 for
    every d_model >= 8, so d_k = exp(-2k)). Returns `[h, w, d_model]`; add it to an NHWC feature map.

    Follows the reference's float32 operation order (float32 exponent and position products), which
    reproduces the fixtures' `buffer/pe` to within 1e-6.
    """
    if d_model <= 0 or d_model % 4 != 0:
        raise ValueError(f"d_model must be a positive multiple of 4, got {d_model}")
    if h <= 0 or w <= 0:
        raise ValueError(f"h and w must be positive grid sizes, got h={h}, w={w}")
    if temp_bug_fix:
        factor = -math.log(10000.0) / (d_model // 2)
    else:
        # Python operator precedence in the reference: (-log(1e4) / d_model) // 2.
        factor = (-math.log(10000.0) / d_model) // 2
    # A constant table from static sizes: numpy, so jit callers get a baked-in constant. The exponent and
    # the position products are float32 as in the reference; exp/sin/cos are evaluated in float64 on those
    # float32 values and rounded once (torch's float32 exp/sin are within an ulp of that).
    exponents = np.arange(0, d_model // 2, 2, dtype=np.float32) * np.float32(factor)
    div_term = np.exp(exponents.astype(np.float64)).astype(np.float32)  # [d_model // 4]
    x = np.arange(1, w + 1, dtype=np.float32)[None, :, None] * div_term  # [1, w, K] float32
    y = np.arange(1, h + 1, dtype=np.float32)[:, None, None] * div_term  # [h, 1, K] float32
    x = np.broadcast_to(x, (h, w, d_model // 4)).astype(np.float64)
    y = np.broadcast_to(y, (h, w, d_model // 4)).astype(np.float64)
    table = np.stack([np.sin(x), np.cos(x), np.sin(y), np.cos(y)], axis=-1).astype(np.float32)  # [h, w, K, 4]
    return jnp.asarray(table.reshape(h, w, d_model), dtype=dtype)


def normalize_keypoints_3d(
    kpts: Float[ArrayLike, "B N 3"], valid: Bool[ArrayLike, "B N"] | None = None
) -> Float[Array | np.ndarray, "B N 3"]:
    """Centre each element's 3D points and scale by 0.6 x the largest box extent of element 0 (SPEC 1.5).

    Reference quirk (10.3): the extent of batch element 0 scales every element; the centre is each
    element's own mean. With `valid` `[B, N]` (True = real point), padded points are excluded from the mean
    and the extent, so padding never changes the result for real points. Returns `[B, N, 3]` (padded points
    are normalised with the same centre/scale; mask them downstream), a numpy array for numpy kpts
    without valid.
    """
    if kpts.ndim != 3 or kpts.shape[-1] != 3:
        raise ValueError(f"kpts must have shape [B, N, 3], got {list(kpts.shape)}")
    if valid is not None and tuple(valid.shape) != tuple(kpts.shape[:2]):
        raise ValueError(f"valid must have shape [B, N] = {list(kpts.shape[:2])}, got {list(valid.shape)}")
    if valid is None:
        first = kpts[0]
        extent = first.max(axis=0) - first.min(axis=0)  # [3]
        center = kpts.mean(axis=-2)  # [B, 3]
    else:
        v = valid[..., None]
        first, v0 = kpts[0], v[0]
        big = jnp.asarray(jnp.finfo(kpts.dtype).max, kpts.dtype)
        extent = jnp.where(v0, first, -big).max(axis=0) - jnp.where(v0, first, big).min(axis=0)
        count = jnp.maximum(v.sum(axis=-2), 1).astype(kpts.dtype)  # [B, 1]
        center = jnp.where(v, kpts, 0).sum(axis=-2) / count
    scale = extent.max() * 0.6
    return (kpts - center[:, None, :]) / scale


def instance_norm_channels(x: Float[ArrayLike, "*B C"], eps: float = 1e-5) -> Float[Array, "*B C"]:
    """Normalise each point over its channels (mean, biased variance, no affine).

    This is what the reference's `nn.InstanceNorm1d(C)` does to a `[B, N, C]` tensor (SPEC 1.5, quirk 10.2):
    it treats N as channels, so it is a LayerNorm without parameters. Args: x `[*B, C]`. Returns `[*B, C]`.
    """
    if x.ndim < 1:
        raise ValueError(f"x must have shape [*B, C] (at least 1 dim), got {list(x.shape)}")
    mean = x.mean(axis=-1, keepdims=True)
    var = jnp.mean(jnp.square(x - mean), axis=-1, keepdims=True)
    return (x - mean) / jnp.sqrt(var + eps)
