"""Fine stage ops: local windows around coarse cells and the expectation of a window heatmap (SPEC 1.8).

Windows follow torch's `F.unfold(kernel=window, stride=stride, padding=window // 2)` on an NHWC fine map:
the window of coarse cell (row, col) is centred on fine pixel (stride * row, stride * col), window index
`ww = dy * window + dx` (row-major), zero padding outside the map.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int


def _check_window(window: int, stride: int) -> None:
    if not isinstance(window, (int, np.integer)) or window <= 0 or window % 2 != 1:
        raise ValueError(
            f"window must be a positive odd int (windows are centred on a pixel), got {window!r}"
        )
    if not isinstance(stride, (int, np.integer)) or stride <= 0:
        raise ValueError(f"stride must be a positive int, got {stride!r}")


def _check_fine_map(feat: Array | np.ndarray, stride: int, batched: bool) -> None:
    if batched and feat.ndim < 3:
        raise ValueError(f"feat must have shape [*B, H, W, C] (at least 3 dims), got {list(feat.shape)}")
    if not batched and feat.ndim != 3:
        raise ValueError(
            f"feat must have shape [H, W, C] (one element; vmap for batches), got {list(feat.shape)}"
        )
    h, w = feat.shape[-3], feat.shape[-2]
    if h % stride or w % stride:
        raise ValueError(
            f"feat must have H and W divisible by stride={stride} (one coarse cell per stride x stride "
            f"fine pixels), got H={h}, W={w}"
        )


def _pad_hw(feat: Array | np.ndarray, pad: int) -> Array:
    widths = [(0, 0)] * (feat.ndim - 3) + [(pad, pad), (pad, pad), (0, 0)]
    return jnp.pad(feat, widths)


@functools.partial(jax.jit, inline=True, static_argnames=('window', 'stride'))
def unfold_windows(feat: Float[ArrayLike, "*B H W C"], window: int, stride: int) -> Float[Array, "*B L WW C"]:
    """All `window x window` windows of a fine map, one per coarse cell (torch `F.unfold` layout).

    Args: feat `[*B, H, W, C]` fine map (NHWC), H and W multiples of stride; window odd; stride fine pixels
    per coarse cell. Returns `[*B, (H // stride) * (W // stride), window * window, C]`, cells row-major.
    """
    _check_window(window, stride)
    _check_fine_map(feat, stride, batched=True)
    h, w = feat.shape[-3], feat.shape[-2]
    hc, wc = h // stride, w // stride
    padded = _pad_hw(feat, window // 2)
    # One gather: window (dy, dx) of cell (r, c) reads padded pixel (stride * r + dy, stride * c + dx).
    offsets = np.arange(window)
    rows = (np.arange(hc) * stride)[:, None] + offsets[None, :]  # [hc, window]
    cols = (np.arange(wc) * stride)[:, None] + offsets[None, :]  # [wc, window]
    out = padded[..., rows[:, None, :, None], cols[None, :, None, :], :]  # [*B, hc, wc, window, window, C]
    return out.reshape(*feat.shape[:-3], hc * wc, window * window, feat.shape[-1])


@functools.partial(jax.jit, inline=True, static_argnames=('grid_w', 'window', 'stride'))
def gather_windows(
    feat: Float[ArrayLike, "H W C"], cell_ids: Int[ArrayLike, " M"], grid_w: int, window: int, stride: int
) -> Float[Array, "M WW C"]:
    """The windows of selected coarse cells only, equal to `unfold_windows(feat, ...)[cell_ids]`.

    One element (vmap for batches). Args: feat `[H, W, C]`; cell_ids `[M]` int, `row * grid_w + col`, in
    `[0, (H // stride) * grid_w)` (ids outside are clamped to that range); grid_w = W // stride.
    Returns `[M, window * window, C]`.
    """
    _check_fine_map(feat, stride, batched=False)
    if cell_ids.ndim != 1:
        raise ValueError(f"cell_ids must have shape [M], got {list(cell_ids.shape)}")
    return gather_windows_stacked(feat[None], jnp.zeros(cell_ids.shape, jnp.int32), cell_ids,
                                  grid_w, window, stride)


@functools.partial(jax.jit, inline=True, static_argnames=('grid_w', 'window', 'stride'))
def gather_windows_stacked(
    feats: Float[ArrayLike, "N H W C"], image_ids: Int[ArrayLike, " M"], cell_ids: Int[ArrayLike, " M"],
    grid_w: int, window: int, stride: int,
) -> Float[Array, "M WW C"]:
    """Window m of image `image_ids[m]`'s fine map at its coarse cell `cell_ids[m]`: `gather_windows` over a
    stack of maps in one gather, without copying any map per row.

    Args: feats `[N, H, W, C]`, the fine maps of N images of one size; image_ids `[M]` int in `[0, N)`;
    cell_ids `[M]` int as in `gather_windows` (clamped to the grid). Returns `[M, window * window, C]`.
    """
    _check_window(window, stride)
    _check_fine_map(feats, stride, batched=True)
    if feats.ndim != 4:
        raise ValueError(f"feats must have shape [N, H, W, C], got {list(feats.shape)}")
    if cell_ids.ndim != 1 or image_ids.shape != cell_ids.shape:
        raise ValueError(f"image_ids and cell_ids must both have shape [M], got {list(image_ids.shape)} and "
                         f"{list(cell_ids.shape)}")
    if grid_w * stride != feats.shape[2]:
        raise ValueError(f"grid_w must equal W // stride = {feats.shape[2] // stride}, got {grid_w}")
    padded = _pad_hw(feats, window // 2)
    # Clamp so that a padding id (e.g. -1 or L) reads a real window instead of wrapping around.
    ids = jnp.clip(cell_ids, 0, (feats.shape[1] // stride) * grid_w - 1)
    img = jnp.clip(image_ids, 0, feats.shape[0] - 1)
    row = (ids // grid_w) * stride
    col = (ids % grid_w) * stride
    offsets = jnp.arange(window)
    rows = row[:, None] + offsets[None, :]  # [M, window] in padded coordinates
    cols = col[:, None] + offsets[None, :]
    out = padded[img[:, None, None], rows[:, :, None], cols[:, None, :]]  # [M, window, window, C]
    return out.reshape(cell_ids.shape[0], window * window, feats.shape[-1])


def _normalized_grid(n: int) -> np.ndarray:
    """kornia's normalised meshgrid axis in float32: `(i / (n - 1) - 0.5) * 2`, 0 for a single cell.

    Bit-identical to kornia's `create_meshgrid(normalized_coordinates=True)`; torch.linspace(-1, 1, n)
    differs from it in the last bit for some n.
    """
    i = np.arange(n, dtype=np.float32)
    if n == 1:
        return i * np.float32(0)
    return ((i / np.float32(n - 1)) - np.float32(0.5)) * np.float32(2)


@functools.partial(jax.jit, inline=True)
def spatial_expectation(
    heatmap: Float[ArrayLike, "M Hh Ww"],
) -> tuple[Float[Array, "M 2"], Float[Array, " M"]]:
    """Expected (x, y) of normalised heatmaps on the grid linspace(-1, 1) and the summed std (SPEC 1.8).

    kornia's `spatial_expectation2d(normalized=True)`: x along columns, y along rows. The std is
    `sum over x, y of sqrt(clamp(E[g^2] - E[g]^2, 1e-10))`, the reference's FineMatching. Args: heatmap
    `[M, Hh, Ww]` (each sums to 1). Returns coords `[M, 2]` (x, y) in [-1, 1] and std `[M]`.
    """
    if heatmap.ndim != 3:
        raise ValueError(f"heatmap must have shape [M, H, W], got {list(heatmap.shape)}")
    dtype = heatmap.dtype
    pos_x = jnp.asarray(_normalized_grid(heatmap.shape[2]), dtype)
    pos_y = jnp.asarray(_normalized_grid(heatmap.shape[1]), dtype)
    gx = jnp.broadcast_to(pos_x[None, :], heatmap.shape[1:]).reshape(-1)  # [Hh*Ww]
    gy = jnp.broadcast_to(pos_y[:, None], heatmap.shape[1:]).reshape(-1)
    flat = heatmap.reshape(heatmap.shape[0], -1)
    x = jnp.sum(flat * gx, axis=-1)
    y = jnp.sum(flat * gy, axis=-1)
    coords = jnp.stack([x, y], axis=-1)
    second = jnp.stack([jnp.sum(flat * gx**2, axis=-1), jnp.sum(flat * gy**2, axis=-1)], axis=-1)
    var = second - coords**2
    std = jnp.sum(jnp.sqrt(jnp.maximum(var, jnp.asarray(1e-10, dtype))), axis=-1)
    return coords, std


@functools.partial(jax.jit, inline=True)
def fine_expectation(
    feat_ref: Float[ArrayLike, "M C"], feat_win: Float[ArrayLike, "M WW C"]
) -> Float[Array, "M 3"]:
    """Sub-pixel offset of each match: expectation of softmax(ref . window / sqrt(C)) (SPEC 1.8).

    Args: feat_ref `[M, C]` the reference token (3D point token, or the centre token WW // 2 of image0's
    window); feat_win `[M, WW, C]` the other side's window tokens, WW = W * W. Returns expec_f `[M, 3]` =
    (x, y, std), x and y in normalised window coordinates in [-1, 1].
    """
    if feat_ref.ndim != 2:
        raise ValueError(f"feat_ref must have shape [M, C], got {list(feat_ref.shape)}")
    if feat_win.ndim != 3 or feat_win.shape[0] != feat_ref.shape[0] or feat_win.shape[2] != feat_ref.shape[1]:
        raise ValueError(
            f"feat_win must have shape [M, WW, C] = [{feat_ref.shape[0]}, WW, {feat_ref.shape[1]}], "
            f"got {list(feat_win.shape)}"
        )
    ww = feat_win.shape[1]
    w = math.isqrt(ww)
    if w * w != ww:
        raise ValueError(f"feat_win must have a square window count WW = W * W, got WW={ww}")
    dtype = jnp.result_type(feat_ref.dtype, feat_win.dtype)
    sim = jnp.einsum("mc,mrc->mr", feat_ref.astype(dtype), feat_win.astype(dtype))
    # The reference multiplies by the Python float 1 / sqrt(C) (its softmax_temp).
    heat = jax.nn.softmax(sim * (1.0 / feat_ref.shape[1] ** 0.5), axis=-1)
    coords, std = spatial_expectation(heat.reshape(-1, w, w))
    return jnp.concatenate([coords, std[:, None]], axis=-1)
