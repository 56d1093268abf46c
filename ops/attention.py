"""Multi-head attention kernels of the LoFTR / OnePose++ transformers (linear and full softmax attention).

Both work on per-head tensors `[*B, L, H, D]` (queries) and `[*B, S, H, D]` (keys, values), any leading batch
shape. The projections, head split and merge live in the Flax layers (nets/); these functions are the pure
numerics so they can be checked against the torch reference in isolation.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float


def _check_qkv(q: Array | np.ndarray, k: Array | np.ndarray, v: Array | np.ndarray) -> None:
    """Static shape checks shared by both attention kernels (raise ValueError naming the argument)."""
    if q.ndim < 3:
        raise ValueError(f"q must have shape [*B, L, H, D] (at least 3 dims), got {q.shape}")
    if k.ndim != q.ndim:
        raise ValueError(f"k must have shape [*B, S, H, D] with the same rank as q {q.shape}, got {k.shape}")
    if v.shape != k.shape:
        raise ValueError(f"v must have shape [*B, S, H, D] = {k.shape} (the shape of k), got {v.shape}")
    if k.shape[:-3] != q.shape[:-3] or k.shape[-2:] != q.shape[-2:]:
        raise ValueError(
            f"k must have shape [*B, S, H, D] = [{q.shape[:-3]}, S, {q.shape[-2]}, {q.shape[-1]}] "
            f"matching q {q.shape}, got {k.shape}"
        )


def _check_mask(mask: Array | np.ndarray | None, expected: tuple[int, ...], name: str) -> None:
    if mask is not None and tuple(mask.shape) != tuple(expected):
        raise ValueError(f"{name} must have shape {list(expected)} ([*B, length]), got {list(mask.shape)}")


@functools.partial(jax.jit, inline=True, static_argnames=("axis",))
def masked_softmax(
    x: Float[ArrayLike, "*shape"], mask: Bool[ArrayLike, "*#shape"] | None, axis: int
) -> Float[Array, "*shape"]:
    """Softmax over `axis` where entries with mask False are excluded (weight exactly 0).

    `mask` broadcasts against `x`. A slice whose entries are all masked gets all zeros (not NaN), and the
    gradient stays finite there: masked logits are replaced before `exp` rather than set to -inf.
    """
    if mask is None:
        return jax.nn.softmax(x, axis=axis)
    mask = jnp.broadcast_to(mask, x.shape)
    neg = jnp.asarray(-jnp.inf, x.dtype)
    x_max = jnp.max(jnp.where(mask, x, neg), axis=axis, keepdims=True)
    x_max = jax.lax.stop_gradient(jnp.where(jnp.isfinite(x_max), x_max, jnp.zeros_like(x_max)))
    shifted = jnp.where(mask, x - x_max, jnp.zeros_like(x))
    e = jnp.where(mask, jnp.exp(shifted), jnp.zeros_like(x))
    denom = jnp.sum(e, axis=axis, keepdims=True)
    return e / jnp.where(denom > 0, denom, jnp.ones_like(denom))


@functools.partial(jax.jit, inline=True, static_argnames=("eps",))
def linear_attention(
    q: Float[ArrayLike, "*B L H D"],
    k: Float[ArrayLike, "*B S H D"],
    v: Float[ArrayLike, "*B S H D"],
    q_mask: Bool[ArrayLike, "*B L"] | None = None,
    kv_mask: Bool[ArrayLike, "*B S"] | None = None,
    eps: float = 1e-6,
) -> Float[Array, "*B L H D"]:
    """Linear attention with the elu+1 feature map (Katharopoulos et al. 2020), as in LoFTR (SPEC 1.6).

    Args: q `[*B, L, H, D]` queries; k, v `[*B, S, H, D]` keys and values; q_mask `[*B, L]`, kv_mask `[*B, S]`
    bool (True = real token). Returns messages `[*B, L, H, D]` in the dtype of q.
    """
    _check_qkv(q, k, v)
    _check_mask(q_mask, q.shape[:-2], "q_mask")
    _check_mask(kv_mask, k.shape[:-2], "kv_mask")
    dtype = jnp.result_type(q.dtype, k.dtype, v.dtype)
    q, k, v = q.astype(dtype), k.astype(dtype), v.astype(dtype)
    feat_q = jax.nn.elu(q) + 1
    feat_k = jax.nn.elu(k) + 1
    if q_mask is not None:
        feat_q = feat_q * q_mask[..., None, None].astype(dtype)
    if kv_mask is not None:
        kv = kv_mask[..., None, None].astype(dtype)
        feat_k = feat_k * kv
        v = v * kv
    # The reference divides v by the static source length S before the KV product and multiplies the
    # messages by S afterwards (a float32 range guard); with masks it still uses the padded S (SPEC 1.6).
    length = k.shape[-3]
    v = v / length
    kv_sum = jnp.einsum("...shd,...shv->...hdv", feat_k, v)
    z = 1 / (jnp.einsum("...lhd,...hd->...lh", feat_q, feat_k.sum(axis=-3)) + eps)
    msg = jnp.einsum("...lhd,...hdv->...lhv", feat_q, kv_sum) * z[..., None]
    return msg * length


@functools.partial(jax.jit, inline=True)
def full_attention(
    q: Float[ArrayLike, "*B L H D"],
    k: Float[ArrayLike, "*B S H D"],
    v: Float[ArrayLike, "*B S H D"],
    q_mask: Bool[ArrayLike, "*B L"] | None = None,
    kv_mask: Bool[ArrayLike, "*B S"] | None = None,
) -> Float[Array, "*B L H D"]:
    """Scaled dot-product attention softmax(Q K^T / sqrt(D)) V per head (LoFTR's FullAttention).

    Args: q `[*B, L, H, D]`; k, v `[*B, S, H, D]`; q_mask `[*B, L]`, kv_mask `[*B, S]` bool (True = real).
    Masked keys get weight 0. Where the reference would produce NaN (a query with every key masked, or a
    masked query) this returns zeros. Returns `[*B, L, H, D]`.
    """
    _check_qkv(q, k, v)
    _check_mask(q_mask, q.shape[:-2], "q_mask")
    _check_mask(kv_mask, k.shape[:-2], "kv_mask")
    dtype = jnp.result_type(q.dtype, k.dtype, v.dtype)
    q, k, v = q.astype(dtype), k.astype(dtype), v.astype(dtype)
    logits = jnp.einsum("...lhd,...shd->...hls", q, k) / jnp.sqrt(jnp.asarray(q.shape[-1], dtype))
    mask = None
    if kv_mask is not None:
        mask = kv_mask[..., None, None, :]  # [*B, 1, 1, S]
    if q_mask is not None:
        qm = q_mask[..., None, :, None]  # [*B, 1, L, 1]
        mask = qm if mask is None else qm & mask
    weights = masked_softmax(logits, mask, axis=-1)
    return jnp.einsum("...hls,...shd->...lhd", weights, v)
