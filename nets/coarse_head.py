"""Dual-softmax coarse matching head shared by LoFTR and the OnePose++ matcher (SPEC 1.7, 2.2).

Fixed-size outputs: every match array has K = max_matches slots and a `valid` mask (docs/architecture.md, convention 2).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float
from onepose_jax.nets.configs import CoarseMatchingConfig
from onepose_jax.ops.matching import dual_softmax, dual_softmax_matches, mutual_matches, similarity


class MatchIds(NamedTuple):
    """Batched fixed-size matches: i_ids, j_ids int32 [B, K] (row / column of conf), mconf [B, K],
    valid bool [B, K] (valid rows first, i ascending), num int32 [B] (matches before truncation to K)."""

    i_ids: jax.Array
    j_ids: jax.Array
    mconf: jax.Array
    valid: jax.Array
    num: jax.Array


def confidence(feat0, feat1, temperature: float, mask0=None, mask1=None):
    """Dual-softmax confidence [B, L, S] of feat0 [B, L, C] against feat1 [B, S, C]; masks bool [B, L] / [B, S]."""
    return dual_softmax(similarity(feat0, feat1, temperature), mask0, mask1)


def select_matches(
    conf, cfg: CoarseMatchingConfig, eligible0, eligible1, thr: float | Float[Array, ""] | None = None
) -> MatchIds:
    """Threshold, eligibility (border / padding) and mutual nearest neighbours, then fixed-size extraction.

    Args: conf [B, L, S]; eligible0 bool [B, L] or None, eligible1 bool [B, S] or None (rows / columns that may
    match: border mask and padding); thr overrides cfg.thr (a Python float, or a scalar array so that one
    compiled forward serves every threshold).
    """
    thr, k = _threshold_and_slots(cfg, thr, conf.shape[-2], conf.shape[-1])
    m = mutual_matches(conf, thr, eligible0, eligible1, k)
    return MatchIds(m.i_ids, m.j_ids, m.mconf, m.valid, m.num)


def _threshold_and_slots(cfg: CoarseMatchingConfig, thr, rows: int, cols: int):
    """The threshold (thr, or the config's) and the static number of match slots K (the config's, or min(L, S),
    which mutual nearest neighbours never exceed)."""
    return (cfg.thr if thr is None else thr), (cfg.max_matches or min(rows, cols))


#: From this many confidence entries per pair (L x S) on, `select_matches_from_features` computes the matches
#: block by block instead of through the matrix. Measured on the SfM's pair program (shipped tiny LoFTR, batch 4;
#: blocked against matrix, docs/benchmarks.md, "SfM stages"): 2-core Zen 3, 256 px (1024 x 1024) 34.5 against
#: 32.7 ms per pair, 384 px (2304^2) 112 against 133, 512 px (4096^2) 198 against 301; 2-core Zen 5, 256 px, the
#: whole coarse stage of 240 pairs 3.35-3.61 s against 4.17-4.47 s. So 256 px pairs (2^20 entries) take the
#: blocked path: 20 % faster on a Zen 5, 5 % slower on a Zen 3. Smaller ones keep the matrix (the 2D-3D matcher
#: at 256 px with a cloud of up to 768 points, whose point bucket stays below 1024).
BLOCKED_MIN_ENTRIES = 1 << 20


def select_matches_from_features(
    feat0, feat1, cfg: CoarseMatchingConfig, eligible0, eligible1, thr: float | Float[Array, ""] | None = None,
    mask0=None, mask1=None,
) -> MatchIds:
    """The matches of `select_matches(confidence(feat0, feat1, cfg.temperature, mask0, mask1), cfg, eligible0,
    eligible1, thr)`, for inference that needs only the matches: from `BLOCKED_MIN_ENTRIES` entries per pair on
    without the confidence matrix (`ops.matching.dual_softmax_matches`, the same matches up to float32
    rounding), below it through the matrix (where that is faster).

    Args: feat0 [B, L, C], feat1 [B, S, C] (the coarse transformer's outputs); mask0 / mask1 the rows and
    columns that take part in the softmaxes (padding; None: all); the rest as `select_matches`.
    """
    if feat0.shape[-2] * feat1.shape[-2] < BLOCKED_MIN_ENTRIES:
        conf = confidence(feat0, feat1, cfg.temperature, mask0, mask1)
        return select_matches(conf, cfg, eligible0, eligible1, thr)
    thr, k = _threshold_and_slots(cfg, thr, feat0.shape[-2], feat1.shape[-2])
    m = dual_softmax_matches(feat0, feat1, cfg.temperature, thr, eligible0, eligible1, k, mask0, mask1)
    return MatchIds(m.i_ids, m.j_ids, m.mconf, m.valid, m.num)


def cell_corners(ids, grid_w: int, cell_size: float, scale_xy=None):
    """Pixel (x, y) of coarse cells: (id % grid_w, id // grid_w) * cell_size * scale_xy (no +0.5, SPEC 10.7).

    Args: ids int [B, K]; scale_xy [B, 2] (x, y) image scale or None. Returns [B, K, 2] float32.
    """
    xy = jnp.stack([ids % grid_w, ids // grid_w], axis=-1).astype(jnp.float32) * jnp.float32(cell_size)
    if scale_xy is not None:
        xy = xy * scale_xy[:, None, :].astype(jnp.float32)
    return xy


def check_scale(scale_xy, batch: int, name: str) -> None:
    """Raise ValueError unless scale_xy is None or [batch, 2]."""
    if scale_xy is not None and tuple(scale_xy.shape) != (batch, 2):
        raise ValueError(f"{name} must be [B, 2] = [{batch}, 2] (x, y scale), got {tuple(scale_xy.shape)}")
