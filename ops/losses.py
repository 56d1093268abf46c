"""Training losses of LoFTR and OnePose++: focal loss on the coarse confidence matrix, fine l2 (with std).

Formulas: SPEC 3 (OnePose++ `src/lightning_model/losses.py`) and LoFTR `src/losses/loftr_loss.py`. The reference
gathers entries with boolean indexing (data-dependent sizes); here every entry stays in place and masks select
them, so shapes are static and the functions jit and vmap. Means are taken over the selected entries only.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Shaped

CONF_CLAMP = 1e-6  # SPEC 3: conf clamped to [1e-6, 1 - 1e-6] before the logs


@dataclass(frozen=True)
class FocalLossConfig:
    """Coefficients of `focal_loss`; pass them as `focal_loss(conf, gt, **dataclasses.asdict(cfg))`.

    `neg_alpha=None` weights negatives by `1 - alpha` (OnePose++). LoFTR's dense supervision weights them by
    `alpha` itself (its `loss_neg = -alpha * ...`), reproduced with `neg_alpha=alpha`. LoFTR's default for
    dual-softmax (`SPARSE_SPVS = True`, also the outdoor config) supervises positives only: `neg_weight=0`.
    """

    alpha: float = 0.5
    gamma: float = 2.0
    pos_weight: float = 1.0
    neg_weight: float = 1.0
    neg_alpha: float | None = None


ONEPOSE_PLUS_FOCAL = FocalLossConfig()  # SPEC 3: alpha 0.5, gamma 2, both weights 1
LOFTR_SPARSE_FOCAL = FocalLossConfig(alpha=0.25, gamma=2.0, neg_weight=0.0)  # LoFTR default / outdoor ds
LOFTR_DENSE_FOCAL = FocalLossConfig(alpha=0.25, gamma=2.0, neg_alpha=0.25)  # LoFTR with SPARSE_SPVS False


def _masked_mean(x: Array, mask: Array) -> Array:
    """Mean of `x` over `mask`; 0 (with zero gradient) when the mask is empty."""
    n = jnp.sum(mask)
    total = jnp.sum(jnp.where(mask, x, jnp.zeros_like(x)))
    return total / jnp.maximum(n, 1).astype(x.dtype)


@functools.partial(jax.jit, inline=True, static_argnames=('gamma', 'pos_weight', 'neg_weight', 'neg_alpha'))
def focal_loss(
    conf: Float[ArrayLike, "*b L0 L1"],
    conf_gt: Shaped[ArrayLike, "*b L0 L1"],
    *,
    alpha: float | Float[ArrayLike, ""] = 0.5,
    gamma: float = 2.0,
    pos_weight: float = 1.0,
    neg_weight: float = 1.0,
    neg_alpha: float | None = None,
    valid0: Bool[ArrayLike, "*b L0"] | None = None,
    valid1: Bool[ArrayLike, "*b L1"] | None = None,
    weight: Float[ArrayLike, "*b L0 L1"] | None = None,
) -> Float[Array, ""]:
    """Focal loss of a confidence matrix against 0/1 ground truth (SPEC 3), pooled over all leading dims.

    `c = clip(conf, 1e-6, 1 - 1e-6)`; `L_pos = -alpha (1 - c)^gamma log c` over entries with `conf_gt == 1`,
    `L_neg = -neg_alpha' c^gamma log(1 - c)` over `conf_gt == 0` (`neg_alpha' = 1 - alpha` unless given);
    `loss = pos_weight mean(L_pos) + neg_weight mean(L_neg)`. Entries with other GT values are ignored.

    Masks: `valid0 [*b, L0]` / `valid1 [*b, L1]` drop padded rows / columns from the loss *and* from the means'
    counts (our static-shape padding, e.g. 3D points padded to a bucket). `weight [*b, L0, L1]` is the
    reference's element weight (LoFTR/OnePose++ `mask0 x mask1` of zero-padded images): it multiplies the
    terms but weighted-out entries still count in the means, as in the reference.

    No positive (or no negative) entry: that mean is 0, so `loss = neg_weight mean(L_neg)`; this equals both
    references (OnePose++ drops the term; LoFTR adds a dummy entry with weight 0). Nothing selected at all
    gives 0 (OnePose++ would return NaN). Gradients are finite everywhere (the clamp keeps the logs finite).
    """
    conf = jnp.asarray(conf)
    conf_gt = jnp.asarray(conf_gt)
    if conf.ndim < 2:
        raise ValueError(f"conf must have shape [*B, L0, L1], got {tuple(conf.shape)}")
    if conf_gt.shape != conf.shape:
        raise ValueError(
            f"conf_gt must have the shape of conf {tuple(conf.shape)}, got {tuple(conf_gt.shape)}"
        )
    valid = jnp.ones(conf.shape, bool)
    if valid0 is not None:
        valid0 = jnp.asarray(valid0)
        if valid0.shape != conf.shape[:-1]:
            raise ValueError(
                f"valid0 must have shape {tuple(conf.shape[:-1])} ([*B, L0]), got {tuple(valid0.shape)}"
            )
        valid = valid & valid0[..., :, None]
    if valid1 is not None:
        valid1 = jnp.asarray(valid1)
        expected = conf.shape[:-2] + conf.shape[-1:]
        if valid1.shape != expected:
            raise ValueError(
                f"valid1 must have shape {tuple(expected)} ([*B, L1]), got {tuple(valid1.shape)}"
            )
        valid = valid & valid1[..., None, :]
    pos = valid & (conf_gt == 1)
    neg = valid & (conf_gt == 0)
    # Padded entries may hold anything (NaN included); replace them before any arithmetic so neither the
    # value nor the gradient can see them.
    c = jnp.clip(jnp.where(valid, conf, jnp.full_like(conf, 0.5)), CONF_CLAMP, 1.0 - CONF_CLAMP)
    a_neg = 1.0 - alpha if neg_alpha is None else neg_alpha
    loss_pos = -alpha * jnp.power(1.0 - c, gamma) * jnp.log(c)
    loss_neg = -a_neg * jnp.power(c, gamma) * jnp.log(1.0 - c)
    if weight is not None:
        weight = jnp.asarray(weight)
        if weight.shape != conf.shape:
            raise ValueError(
                f"weight must have the shape of conf {tuple(conf.shape)}, got {tuple(weight.shape)}"
            )
        w = jnp.where(valid, weight, jnp.zeros_like(weight)).astype(c.dtype)
        loss_pos, loss_neg = loss_pos * w, loss_neg * w
    return pos_weight * _masked_mean(loss_pos, pos) + neg_weight * _masked_mean(loss_neg, neg)


def _fine_inputs(
    expec_f: Array | np.ndarray,
    expec_f_gt: Array | np.ndarray,
    valid: Array | np.ndarray | None,
    min_cols: int,
) -> tuple:
    expec_f, expec_f_gt = jnp.asarray(expec_f), jnp.asarray(expec_f_gt)
    if expec_f_gt.ndim != 2 or expec_f_gt.shape[-1] != 2:
        raise ValueError(
            f"expec_f_gt must have shape [M, 2] (normalised x, y offsets), got {tuple(expec_f_gt.shape)}"
        )
    if expec_f.ndim != 2 or expec_f.shape[0] != expec_f_gt.shape[0] or expec_f.shape[1] < min_cols:
        raise ValueError(
            f"expec_f must have shape [{expec_f_gt.shape[0]}, {max(min_cols, 2)}{'' if min_cols == 3 else '+'}]"
            f"{' (x, y, std)' if min_cols == 3 else ''}, got {tuple(expec_f.shape)}"
        )
    m = expec_f_gt.shape[0]
    valid = jnp.ones((m,), bool) if valid is None else jnp.asarray(valid)
    if valid.shape != (m,):
        raise ValueError(f"valid must have shape [{m}] (one flag per match), got {tuple(valid.shape)}")
    # Sanitise padded rows first (see focal_loss): they may hold NaN, which must reach neither value nor grad.
    expec_f = jnp.where(valid[:, None], expec_f, jnp.ones_like(expec_f))
    expec_f_gt = jnp.where(valid[:, None], expec_f_gt, jnp.zeros_like(expec_f_gt))
    return expec_f, expec_f_gt, valid


def _correct_mask(expec_f_gt: Array, valid: Array, correct_thr: float) -> Array:
    """Matches whose GT lies inside the fine window: `||gt||_inf < correct_thr` (LoFTR `fine_correct_thr`)."""
    return valid & (jnp.max(jnp.abs(expec_f_gt), axis=-1) < correct_thr)


@functools.partial(jax.jit, inline=True, static_argnames=('correct_thr',))
def fine_l2_loss(
    expec_f: Float[ArrayLike, "M C"],
    expec_f_gt: Float[ArrayLike, "M 2"],
    valid: Bool[ArrayLike, " M"] | None = None,
    *,
    correct_thr: float = 1.0,
) -> Float[Array, ""]:
    """Plain fine loss (LoFTR `l2`): `mean ||gt - expec_f[:, :2]||^2` over valid matches with `||gt||_inf < thr`.

    `expec_f` `[M, 2]` or `[M, 3]` (a std column is ignored), `expec_f_gt` `[M, 2]` in window-normalised units,
    `valid` `[M]` marks real (not padded) matches. No selected match: loss 0 with zero gradient (LoFTR
    supervises a dummy match then; our static shapes make that unnecessary).
    """
    expec_f, expec_f_gt, valid = _fine_inputs(expec_f, expec_f_gt, valid, 2)
    correct = _correct_mask(expec_f_gt, valid, correct_thr)
    l2 = jnp.sum((expec_f_gt - expec_f[:, :2]) ** 2, axis=-1)
    return _masked_mean(l2, correct)


@functools.partial(jax.jit, inline=True, static_argnames=('correct_thr',))
def fine_l2_with_std_loss(
    expec_f: Float[ArrayLike, "M 3"],
    expec_f_gt: Float[ArrayLike, "M 2"],
    valid: Bool[ArrayLike, " M"] | None = None,
    *,
    correct_thr: float = 1.0,
) -> Float[Array, ""]:
    """Uncertainty-weighted fine loss (LoFTR / OnePose++ `l2_with_std`, SPEC 3).

    `expec_f` `[M, 3]` = (x, y, std) from the fine expectation, `expec_f_gt` `[M, 2]`, `valid` `[M]`.
    `w = (1/clamp(std, 1e-10)) / mean(1/clamp(std, 1e-10))` with the mean over **all** valid matches (not only
    the correct ones, as in the reference), detached (`stop_gradient`: the net must not lower the loss by
    raising its std); `loss = mean(w ||gt - expec_f[:, :2]||^2)` over valid matches with `||gt||_inf < thr`.
    No selected match: loss 0 with zero gradient, never NaN (the references substitute a dummy match weighted
    0 in LoFTR, 1e-6 in OnePose++; only OnePose++'s dummy adds a non-zero, negligible term).
    """
    expec_f, expec_f_gt, valid = _fine_inputs(expec_f, expec_f_gt, valid, 3)
    correct = _correct_mask(expec_f_gt, valid, correct_thr)
    inv_std = 1.0 / jnp.maximum(expec_f[:, 2], 1e-10)
    mean_inv_std = _masked_mean(inv_std, valid)  # > 0 unless no match is valid
    weight = jax.lax.stop_gradient(inv_std / jnp.where(mean_inv_std > 0, mean_inv_std, 1.0))
    l2 = jnp.sum((expec_f_gt - expec_f[:, :2]) ** 2, axis=-1)
    return _masked_mean(weight * l2, correct)
