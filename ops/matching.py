"""Coarse matching: similarity, dual-softmax confidence, border masks, mutual nearest neighbours and
fixed-size match extraction (SPEC 1.7; LoFTR `coarse_matching.py`).

Confidence matrices are `[*B, L, S]`: rows are the first side (3D points for the 2D-3D matcher, image0 cells
for LoFTR), columns the second side (query / image1 cells, row-major `l = row * w + col`).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int
from onepose_jax.ops.attention import masked_softmax


def _check_matrix(x: Array | np.ndarray, name: str) -> None:
    if x.ndim < 2:
        raise ValueError(f"{name} must have shape [*B, L, S] (at least 2 dims), got {list(x.shape)}")


def _check_side_mask(mask: Array | np.ndarray | None, expected: tuple[int, ...], name: str) -> None:
    if mask is not None and tuple(mask.shape) != tuple(expected):
        raise ValueError(f"{name} must have shape {list(expected)}, got {list(mask.shape)}")


@functools.partial(jax.jit, inline=True, static_argnames=('temperature',))
def similarity(
    feat0: Float[ArrayLike, "*B L C"], feat1: Float[ArrayLike, "*B S C"], temperature: float
) -> Float[Array, "*B L S"]:
    """Scaled dot products `(f0 / sqrt(C)) . (f1 / sqrt(C)) / temperature` (SPEC 1.7).

    Args: feat0 `[*B, L, C]`, feat1 `[*B, S, C]`; temperature as the reference spells it (matcher
    `0.08 + 1e-4`, LoFTR `0.1`). Returns the logits `[*B, L, S]`.
    """
    if feat0.ndim < 2:
        raise ValueError(f"feat0 must have shape [*B, L, C], got {list(feat0.shape)}")
    if feat1.ndim != feat0.ndim or feat1.shape[:-2] != feat0.shape[:-2] or feat1.shape[-1] != feat0.shape[-1]:
        raise ValueError(
            f"feat1 must have shape [*B, S, C] = [{list(feat0.shape[:-2])}, S, {feat0.shape[-1]}] "
            f"matching feat0 {list(feat0.shape)}, got {list(feat1.shape)}"
        )
    dtype = jnp.result_type(feat0.dtype, feat1.dtype)
    scale = jnp.sqrt(jnp.asarray(feat0.shape[-1], dtype))
    # Each side is divided by sqrt(C) before the product, as in the reference (same float32 rounding).
    f0 = feat0.astype(dtype) / scale
    f1 = feat1.astype(dtype) / scale
    return jnp.einsum("...lc,...sc->...ls", f0, f1) / temperature


@functools.partial(jax.jit, inline=True)
def dual_softmax(
    sim: Float[ArrayLike, "*B L S"],
    mask0: Bool[ArrayLike, "*B L"] | None = None,
    mask1: Bool[ArrayLike, "*B S"] | None = None,
) -> Float[Array, "*B L S"]:
    """Dual-softmax confidence `softmax(sim, axis L) * softmax(sim, axis S)` (SPEC 1.7, quirk 10.6).

    Args: sim `[*B, L, S]` logits; mask0 `[*B, L]`, mask1 `[*B, S]` bool (True = real row / column).
    Masked rows and columns take no part in either softmax and get confidence exactly 0 (the reference
    fills them with -1e9, which gives the same values for the real entries). Returns conf `[*B, L, S]`.
    """
    _check_matrix(sim, "sim")
    _check_side_mask(mask0, sim.shape[:-1], "mask0")
    _check_side_mask(mask1, sim.shape[:-2] + sim.shape[-1:], "mask1")
    mask = None
    if mask0 is not None:
        mask = mask0[..., :, None]
    if mask1 is not None:
        mask = mask1[..., None, :] if mask is None else mask & mask1[..., None, :]
    return masked_softmax(sim, mask, axis=-2) * masked_softmax(sim, mask, axis=-1)


def border_mask(h: int, w: int, border: int, *, top_left_only: bool = False) -> Bool[Array, " hw"]:
    """Cells of an `h x w` grid that are eligible for matches, flattened row-major to `[h * w]`.

    LoFTR excludes `border` rows and columns on all four sides. `top_left_only=True` reproduces the
    OnePose++ matcher, whose `[-b:0]` slices are empty so only the top rows and left columns are excluded
    (SPEC 1.7, quirk 10.4). `border <= 0` excludes nothing (as the reference's early return).
    """
    if h <= 0 or w <= 0:
        raise ValueError(f"h and w must be positive grid sizes, got h={h}, w={w}")
    keep = np.ones((h, w), dtype=bool)
    if border > 0:
        keep[:border] = False
        keep[:, :border] = False
        if not top_left_only:
            keep[-border:] = False
            keep[:, -border:] = False
    return jnp.asarray(keep.reshape(h * w))


def mutual_nearest(
    conf: Float[ArrayLike, "*B L S"],
    thr: float | Float[ArrayLike, ""],
    valid0: Bool[ArrayLike, "*B L"] | None = None,
    valid1: Bool[ArrayLike, "*B S"] | None = None,
) -> Bool[Array | np.ndarray, "*B L S"]:
    """Threshold, side masks and mutual-nearest-neighbour test on a confidence matrix (SPEC 1.7).

    `conf > thr` (strict) and valid0 (rows) and valid1 (columns) and `conf` equal to both its row maximum
    and its column maximum. The maxima are taken over the full matrix, masked entries included, as the
    reference does (it border-masks the boolean mask, not the confidences). Args: conf `[*B, L, S]`; thr a
    scalar; valid0 `[*B, L]`, valid1 `[*B, S]` bool. Returns the match mask `[*B, L, S]`
    (numpy when conf and the masks are numpy).
    """
    _check_matrix(conf, "conf")
    _check_side_mask(valid0, conf.shape[:-1], "valid0")
    _check_side_mask(valid1, conf.shape[:-2] + conf.shape[-1:], "valid1")
    mask = conf > thr
    if valid0 is not None:
        mask = mask & valid0[..., :, None]
    if valid1 is not None:
        mask = mask & valid1[..., None, :]
    row_max = conf.max(axis=-1, keepdims=True)
    col_max = conf.max(axis=-2, keepdims=True)
    return mask & (conf == row_max) & (conf == col_max)


class Matches(NamedTuple):
    """Fixed-size coarse matches of one element: `K = max_matches` rows, the first `min(num, K)` valid.

    i_ids int32 `[K]` row index (ascending), j_ids int32 `[K]` column index, mconf `[K]` confidence, valid
    bool `[K]`, num int32 `[]` number of matches before truncation to K. Invalid rows hold 0.
    """

    i_ids: Int[Array, " K"]
    j_ids: Int[Array, " K"]
    mconf: Float[Array, " K"]
    valid: Bool[Array, " K"]
    num: Int[Array, ""]


@functools.partial(jax.jit, inline=True, static_argnames=('max_matches',))
def extract_matches(mask: Bool[ArrayLike, "L S"], conf: Float[ArrayLike, "L S"], max_matches: int) -> Matches:
    """Turn a match mask into `max_matches` fixed-size (i, j, conf) rows, ordered like `torch.where`.

    One element (vmap for batches). As the reference, each row with any True entry gives one match at its
    first True column (`mask.max(dim=-1)`); rows come out in ascending i. Args: mask `[L, S]` bool, conf
    `[L, S]`, max_matches static K. Returns `Matches`.
    """
    if mask.ndim != 2:
        raise ValueError(
            f"mask must have shape [L, S] (one element; vmap for batches), got {list(mask.shape)}"
        )
    if tuple(conf.shape) != tuple(mask.shape):
        raise ValueError(
            f"conf must have shape [L, S] = {list(mask.shape)} like mask, got {list(conf.shape)}"
        )
    _check_max_matches(max_matches)
    # each row's first True column
    j = jnp.argmax(mask, axis=-1).astype(jnp.int32)
    return _compact_rows(mask.any(axis=-1), j, _at(conf, j), max_matches)


def _check_max_matches(max_matches) -> None:
    if not isinstance(max_matches, (int, np.integer)) or max_matches <= 0:
        raise ValueError(f"max_matches must be a positive int (a static size), got {max_matches!r}")


def _compact_rows(has, j, c, max_matches: int) -> Matches:
    """`Matches` of one element from each row's match: has bool [L], its column j int32 [L] and confidence
    c [L]; rows in ascending order, the first `max_matches` kept."""
    num = has.sum().astype(jnp.int32)
    (i_ids,) = jnp.nonzero(has, size=max_matches, fill_value=0)
    i_ids = i_ids.astype(jnp.int32)
    valid = jnp.arange(max_matches) < num
    j_ids = jnp.where(valid, j[i_ids], 0)
    mconf = jnp.where(valid, c[i_ids], jnp.zeros((), c.dtype))
    return Matches(i_ids=i_ids, j_ids=j_ids, mconf=mconf, valid=valid, num=num)


def _at(conf, j):
    """conf [*B, L, S] at each row's column j [*B, L]."""
    return jnp.take_along_axis(conf, j[..., None], axis=-1)[..., 0]


def _row_matches(conf, thr, valid0, valid1):
    """Each row's match as (has bool [*B, L], j int32 [*B, L], conf at (i, j) [*B, L]) from the row's first maximum,
    and whether some row's maximum above `thr` is tied (then the first maximum may not be the match)."""
    row_max = conf.max(axis=-1)
    col_max = conf.max(axis=-2)
    j = jnp.argmax(conf, axis=-1).astype(jnp.int32)
    c = _at(conf, j)
    has = (c > thr) & (c == jnp.take_along_axis(col_max, j, axis=-1))
    if valid0 is not None:
        has = has & valid0
    if valid1 is not None:
        has = has & jnp.take_along_axis(valid1, j, axis=-1)
    # a tied maximum: the last maximum is not the first (reversed argmax, which fuses into the reduction loop;
    # counting the equal entries would write an [*B, L, S] integer array first)
    j_last = conf.shape[-1] - 1 - jnp.argmax(conf[..., ::-1], axis=-1).astype(jnp.int32)
    tied = (j_last != j) & (row_max > thr)
    return has, j, c, tied.any()


@functools.partial(jax.jit, inline=True, static_argnames=('max_matches',))
def mutual_matches(
    conf: Float[ArrayLike, "*B L S"],
    thr: float | Float[ArrayLike, ""],
    valid0: Bool[ArrayLike, "*B L"] | None,
    valid1: Bool[ArrayLike, "*B S"] | None,
    max_matches: int,
) -> Matches:
    """`extract_matches(mutual_nearest(conf, thr, valid0, valid1), conf, max_matches)` over a batch, without the
    `[*B, L, S]` mask: the same matches, exactly, at a fraction of the memory traffic.

    A row's entries that pass `mutual_nearest` are its maxima that are also column maxima, above `thr`, with
    both sides valid; `extract_matches` keeps the first. Where the row maximum is unique that is its first
    maximum (`argmax`), checked against the column maximum, the threshold and the masks: vectors of length L
    and S instead of three L x S arrays. Where some row's maximum above `thr` is tied (equal float32 values:
    rare, but they happen with saturated or repeated features), the whole batch takes the mask path instead.
    Returns `Matches` with a leading batch shape `*B`.
    """
    _check_matrix(conf, "conf")
    _check_side_mask(valid0, conf.shape[:-1], "valid0")
    _check_side_mask(valid1, conf.shape[:-2] + conf.shape[-1:], "valid1")
    _check_max_matches(max_matches)
    conf = jnp.asarray(conf)
    has, j, c, tied = _row_matches(conf, thr, valid0, valid1)

    def from_mask(_):
        mask = mutual_nearest(conf, thr, valid0, valid1)
        return mask.any(axis=-1), jnp.argmax(mask, axis=-1).astype(jnp.int32)

    has, j = jax.lax.cond(tied, from_mask, lambda _: (has, j), None)
    return _compact_batch(has, j, _at(conf, j), max_matches)


def _compact_batch(has, j, c, max_matches: int) -> Matches:
    """`_compact_rows` over the leading batch axes of has, j and c [*B, L]."""
    compact = functools.partial(_compact_rows, max_matches=max_matches)
    for _ in has.shape[:-1]:
        compact = jax.vmap(compact)
    return compact(has, j, c)


def _finite_or_zero(x):
    return jnp.where(jnp.isfinite(x), x, jnp.zeros_like(x))


@functools.partial(jax.jit, inline=True, static_argnames=("temperature", "max_matches", "block"))
def dual_softmax_matches(
    feat0: Float[ArrayLike, "*B L C"],
    feat1: Float[ArrayLike, "*B S C"],
    temperature: float,
    thr: float | Float[ArrayLike, ""],
    valid0: Bool[ArrayLike, "*B L"] | None,
    valid1: Bool[ArrayLike, "*B S"] | None,
    max_matches: int,
    mask0: Bool[ArrayLike, "*B L"] | None = None,
    mask1: Bool[ArrayLike, "*B S"] | None = None,
    block: int = 128,
) -> Matches:
    """The coarse matches of `mutual_matches(dual_softmax(similarity(feat0, feat1, temperature), mask0, mask1),
    thr, valid0, valid1, max_matches)`, computed without the `[*B, L, S]` confidence matrix.

    For inference that needs the matches but not the matrix (the SfM's coarse stage). At 512 x 512 images
    (L = S = 4096) the matrix is 64 MB per pair, and writing such fresh arrays costs more than computing
    them. Here the similarities are computed `block` rows at a time, twice:
    1. each row's softmax statistics (maximum and sum of exponentials), and the columns' by an online
       rescaled sum over the blocks;
    2. each block's confidences from those statistics (`jax.nn.softmax`'s formula on both axes, masked as
       `dual_softmax`), their row maxima and first maximising columns, and the running column maxima.

    The confidences are those of the matrix path up to float32 rounding: the columns' sums of exponentials
    are accumulated in another order (a few units in the last place, 2e-6 relative at most in the tests). So
    the matches are the matrix path's, except that a match whose confidence ties with a rival (or with `thr`)
    within that rounding may go either way. Where some row's maximum above `thr` is tied exactly, the batch
    takes the matrix path instead (as `mutual_matches` does). mask0 / mask1: rows and columns that take part
    in the softmaxes (padding); valid0 / valid1: rows and columns that may match (border, padding).
    Returns `Matches` with a leading batch shape `*B`.
    """
    feat0, feat1 = jnp.asarray(feat0), jnp.asarray(feat1)
    if feat0.ndim < 2 or feat1.ndim != feat0.ndim or feat1.shape[:-2] != feat0.shape[:-2] \
            or feat1.shape[-1] != feat0.shape[-1]:
        raise ValueError(f"feat0 [*B, L, C] and feat1 [*B, S, C] must agree in *B and C, got {list(feat0.shape)} "
                         f"and {list(feat1.shape)}")
    lead, (n0, c_dim), n1 = feat0.shape[:-2], feat0.shape[-2:], feat1.shape[-2]
    if n0 < 1 or n1 < 1:
        raise ValueError(f"feat0 and feat1 need at least one row each, got {list(feat0.shape)} and {list(feat1.shape)}")
    for mask, name, n in ((valid0, "valid0", n0), (mask0, "mask0", n0), (valid1, "valid1", n1), (mask1, "mask1", n1)):
        _check_side_mask(mask, lead + (n,), name)
    _check_max_matches(max_matches)
    if not isinstance(block, int) or block < 1:
        raise ValueError(f"block must be a positive int, got {block!r}")

    b = int(np.prod(lead))
    feat0, feat1 = feat0.reshape(b, n0, c_dim), feat1.reshape(b, n1, c_dim)
    dtype = jnp.result_type(feat0.dtype, feat1.dtype)
    scale = jnp.sqrt(jnp.asarray(c_dim, dtype))
    f0 = feat0.astype(dtype) / scale  # as `similarity`: each side over sqrt(C)
    f1 = feat1.astype(dtype) / scale

    def flat(mask, n):
        return None if mask is None else jnp.asarray(mask).reshape(b, n)

    v0, v1, mask0, mask1 = flat(valid0, n0), flat(valid1, n1), flat(mask0, n0), flat(mask1, n1)
    m0 = jnp.ones((b, n0), bool) if mask0 is None else mask0
    m1 = jnp.ones((b, n1), bool) if mask1 is None else mask1
    # rows padded to whole blocks; the padding rows are masked out of both softmaxes
    r = min(block, n0)
    nb = -(-n0 // r)
    pad = nb * r - n0
    f0b = jnp.pad(f0, ((0, 0), (0, pad), (0, 0))).reshape(b, nb, r, c_dim).swapaxes(0, 1)
    m0b = jnp.pad(m0, ((0, 0), (0, pad))).reshape(b, nb, r).swapaxes(0, 1)
    neg = jnp.asarray(-jnp.inf, dtype)
    zero = jnp.zeros((), dtype)

    def logits(f_blk, m_blk):
        """A block's similarities [b, r, S] and which of them take part in the softmaxes."""
        s = jnp.einsum("brc,bsc->brs", f_blk, f1) / temperature
        return s, m_blk[..., :, None] & m1[:, None, :]

    def exp_shifted(s, shift, keep):
        """exp(s - shift) where kept, 0 elsewhere (as `ops.attention.masked_softmax`: no inf - inf)."""
        return jnp.where(keep, jnp.exp(jnp.where(keep, s - shift, zero)), zero)

    def statistics(carry, xs):
        col_max, col_sum = carry
        s, keep = logits(*xs)
        kept = jnp.where(keep, s, neg)
        row_max = _finite_or_zero(kept.max(axis=-1))
        row_sum = exp_shifted(s, row_max[..., None], keep).sum(axis=-1)
        new_max = jnp.maximum(col_max, kept.max(axis=-2))
        shift = _finite_or_zero(new_max)
        rescale = jnp.where(jnp.isfinite(col_max), jnp.exp(col_max - shift), zero)
        col_sum = col_sum * rescale + exp_shifted(s, shift[:, None, :], keep).sum(axis=-2)
        return (new_max, col_sum), (row_max, row_sum)

    init = (jnp.full((b, n1), neg), jnp.zeros((b, n1), dtype))
    (col_max, col_sum), (row_max, row_sum) = jax.lax.scan(statistics, init, (f0b, m0b))
    col_max = _finite_or_zero(col_max)
    col_den = jnp.where(col_sum > 0, col_sum, jnp.ones_like(col_sum))
    row_den = jnp.where(row_sum > 0, row_sum, jnp.ones_like(row_sum))

    def select(conf_col_max, xs):
        f_blk, m_blk, rmax, rden = xs
        s, keep = logits(f_blk, m_blk)
        conf = (exp_shifted(s, col_max[:, None, :], keep) / col_den[:, None, :]) * \
            (exp_shifted(s, rmax[..., None], keep) / rden[..., None])
        best = conf.max(axis=-1)
        # the maximising column from the count of maxima and the sum of their columns: two plain reductions,
        # which vectorise, where argmax is a (value, index) reduction that does not; several maxima: a tie
        at_max = conf == best[..., None]
        count = at_max.sum(axis=-1, dtype=jnp.int32)
        j = jnp.where(at_max, jax.lax.broadcasted_iota(jnp.int32, conf.shape, 2), 0).sum(axis=-1, dtype=jnp.int32)
        j = jnp.where(count == 1, j, 0)  # (a tie: the batch is redone by the matrix path if it matters)
        return jnp.maximum(conf_col_max, conf.max(axis=-2)), (best, j, count)

    conf_col_max, (best, j, count) = jax.lax.scan(
        select, jnp.zeros((b, n1), dtype), (f0b, m0b, row_max, row_den))

    def rows(x):  # [nb, b, r] -> [b, n0]
        return x.swapaxes(0, 1).reshape(b, nb * r)[:, :n0]

    best, j, count = rows(best), rows(j), rows(count)
    has = (best > thr) & (best == jnp.take_along_axis(conf_col_max, j, axis=-1))
    if v0 is not None:
        has = has & v0
    if v1 is not None:
        has = has & jnp.take_along_axis(v1, j, axis=-1)
    tied = ((count > 1) & (best > thr)).any()

    def from_matrix(_):
        conf = dual_softmax(similarity(feat0, feat1, temperature), mask0, mask1)
        return mutual_matches(conf, thr, v0, v1, max_matches)

    def from_blocks(_):
        return _compact_batch(has, j, best, max_matches)

    m = jax.lax.cond(tied, from_matrix, from_blocks, None)
    return Matches(*(x.reshape(lead + x.shape[1:]) for x in m))
