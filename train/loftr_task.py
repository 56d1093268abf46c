"""Training task of the 2D-2D LoFTR matcher (SPEC 2.0): focal loss on the coarse confidence matrix plus the
uncertainty-weighted fine loss at ground-truth coarse matches, on `data.pair.Pair` batches from `train/loftr_data.py`.

Choices (docs/training.md, "Training LoFTR"):
- Coarse: LoFTR's *sparse* focal loss (alpha 0.25, gamma 2, positives only; `LOFTR_SPARSE_FOCAL`), the variant
  LoFTR trains its dual-softmax models with (`SPARSE_SPVS = True`, the outdoor `loftr_ds` config our SfM
  preset derives from): the dual softmax already normalises every row and column, so raising the GT entries
  lowers the others; `coarse_focal="dense"` switches to the dense variant.
- Fine: LoFTR trains the fine stage at its predicted coarse matches padded with GT ones. With static shapes we
  take a fixed number `num_fine` of GT matches per pair, drawn uniformly without replacement from the pair's
  GT matches (fewer GT matches: the rest are masked out). Only GT matches are used, so every fine target lies
  inside the window (a GT cell is the rounded warp) and no slot is wasted on a wrong coarse match.
- GT: `train.supervision` with the SfM LoFTR preset (9x9 window, occlusion-aware warps).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from onepose_jax.data.pair import Pair
from onepose_jax.ops.files import require_image_side
from onepose_jax.ops.losses import LOFTR_DENSE_FOCAL, LOFTR_SPARSE_FOCAL, fine_l2_with_std_loss, focal_loss
from onepose_jax.train.supervision import SFM_LOFTR, SupervisionConfig, coarse_supervision, fine_supervision


@dataclass(frozen=True)
class LoftrTaskConfig:
    """What the LoFTR task trains on and how its loss is built.

    captures: rendered object (or sequence) folders of training pairs (empty: homography pairs only);
    val_captures: held-out object folders for validation (empty: homography validation pairs only);
    size: square image side of the pairs (multiple of 8); homography_prob: share of homography pairs;
    augment: photometric augmentation of training pairs; length: examples per epoch; data_seed: pair content;
    coarse_focal: "sparse" (LoFTR's dual-softmax default) or "dense"; num_fine: GT matches per pair
    supervising the fine stage; coarse_weight / fine_weight: loss weights (LoFTR: 1 and 1);
    val_rendered / val_homography: held-out pairs per validation (eval/match_quality protocol);
    val_seed: seed of the validation pair sets.
    """

    captures: tuple[str, ...] = ()
    val_captures: tuple[str, ...] = ()
    size: int = 256
    homography_prob: float = 0.3
    augment: bool = True
    length: int = 100_000
    data_seed: int = 0
    coarse_focal: Literal["sparse", "dense"] = "sparse"
    num_fine: int = 128
    coarse_weight: float = 1.0
    fine_weight: float = 1.0
    val_rendered: int = 24
    val_homography: int = 8
    val_seed: int = 0
    supervision: SupervisionConfig = field(default_factory=lambda: SFM_LOFTR)

    def __post_init__(self) -> None:
        require_image_side(self)
        if self.coarse_focal not in ("sparse", "dense"):
            raise ValueError(f"coarse_focal must be 'sparse' or 'dense', got {self.coarse_focal!r}")
        if self.num_fine < 1:
            raise ValueError(f"num_fine must be >= 1, got {self.num_fine}")


def sample_gt_matches(key: jax.Array, matched0: jax.Array, num: int) -> tuple[jax.Array, jax.Array]:
    """Draw `num` GT matches per pair uniformly without replacement.

    key: PRNG key; matched0 [B, L0] bool (cells of image 0 with a GT match). Returns i_ids int32 [B, num]
    and valid [B, num] (False for slots beyond the pair's number of GT matches; their i_ids are arbitrary).
    """
    b, n = matched0.shape
    if num > n:
        raise ValueError(f"num_fine ({num}) exceeds the number of coarse cells ({n})")
    score = jnp.where(matched0, jax.random.uniform(key, (b, n)), -1.0)
    top, i_ids = jax.lax.top_k(score, num)
    return i_ids.astype(jnp.int32), top >= 0


def _pair_supervision(batch: dict, hw: tuple[int, int], config: SupervisionConfig):
    def one(d0, d1, K0, K1, T0, T1):
        return coarse_supervision(d0, d1, K0, K1, T0, T1, image_hw0=hw, image_hw1=hw, config=config)

    return jax.vmap(one)(batch["depth0"], batch["depth1"], batch["K0"], batch["K1"], batch["T_cam0_obj"],
                         batch["T_cam1_obj"])


def _images(batch: dict) -> tuple[jax.Array, jax.Array]:
    img0, img1 = jnp.asarray(batch["image0"]), jnp.asarray(batch["image1"])
    if img0.ndim != 3 or img0.shape != img1.shape:
        raise ValueError(f"image0/image1 must both be [B, H, W] grayscale, got {img0.shape} and {img1.shape}")
    return img0[..., None].astype(jnp.float32), img1[..., None].astype(jnp.float32)


def loftr_loss(model: nnx.Module, batch: dict, key: jax.Array, config: LoftrTaskConfig) -> tuple[jax.Array, dict]:
    """LoFTR training loss of one micro-batch of pairs (keys of `data.pair.BATCH_KEYS`, leading B).

    model: a `nets.loftr.LoFTR` (train mode: BatchNorm on the batch of 2B images). Returns (loss, terms):
    loss = coarse_weight * focal + fine_weight * l2_with_std; terms loss_c, loss_f, gt_per_pair (mean GT
    coarse matches per pair) and fine_per_pair (supervised fine matches per pair).
    """
    img0, img1 = _images(batch)
    hw = tuple(img0.shape[1:3])
    feats = model.features(img0, img1)
    stage = model.coarse(feats)
    sup = _pair_supervision(batch, hw, config.supervision)
    focal = LOFTR_SPARSE_FOCAL if config.coarse_focal == "sparse" else LOFTR_DENSE_FOCAL
    loss_c = focal_loss(stage.conf_matrix, sup.conf_matrix_gt.astype(jnp.int32), **dataclasses.asdict(focal))

    i_ids, slot_valid = sample_gt_matches(key, sup.matched0, config.num_fine)
    j_ids = jnp.take_along_axis(sup.j_ids_gt, i_ids, axis=1)
    expec_gt, fine_valid = jax.vmap(
        lambda s, i, j, v: fine_supervision(s, i, j, hw, match_valid=v, config=config.supervision)
    )(sup, i_ids, j_ids, slot_valid)
    fine = model.fine(feats, i_ids, j_ids, stage)
    loss_f = fine_l2_with_std_loss(fine.expec_f.reshape(-1, 3), expec_gt.reshape(-1, 2), fine_valid.reshape(-1))
    loss = config.coarse_weight * loss_c + config.fine_weight * loss_f
    terms = {"loss_c": loss_c, "loss_f": loss_f,
             "gt_per_pair": jnp.mean(jnp.sum(sup.matched0, axis=1).astype(jnp.float32)),
             "fine_per_pair": jnp.mean(jnp.sum(fine_valid, axis=1).astype(jnp.float32))}
    return loss, terms


def make_loftr_loss(config: LoftrTaskConfig):
    """`loss_fn(model, batch, key)` of the trainer (`train.loop.Task`) for `config`."""

    def loss_fn(model, batch, key):
        return loftr_loss(model, batch, key, config)

    return loss_fn


# ------------------------------------------------------------------------------------------------ data


def make_loftr_data(config: LoftrTaskConfig):
    """The training DataSource: `train.loftr_data.LoftrPairs` over `config.captures` at `config.size`."""
    from onepose_jax.data.view_pairs import PairConfig
    from onepose_jax.train.augment import DEFAULT as DEFAULT_AUGMENT
    from onepose_jax.train.loftr_data import LoftrPairs

    pairs = PairConfig(size=config.size, homography_prob=config.homography_prob if config.captures else 1.0,
                       length=config.length)
    return LoftrPairs(config.captures, pairs, seed=config.data_seed,
                      augment=DEFAULT_AUGMENT if config.augment else None)


# ------------------------------------------------------------------------------------------- validation


def validation_pairs(config: LoftrTaskConfig) -> dict[str, list[Pair]]:
    """Held-out pair sets: "rendered" (val objects, 10-40 degrees, object-centric crops) when `val_captures`
    are given, and "homography" (held-out photographs), both fixed by `val_seed` (eval/match_quality)."""
    from onepose_jax.eval.match_quality import heldout_pairs, homography_eval_pairs

    sets = {}
    if config.val_captures and config.val_rendered:
        sets["rendered"] = heldout_pairs(config.val_captures, config.val_rendered, config.val_seed, size=config.size)
    if config.val_homography:
        sets["homography"] = homography_eval_pairs(config.val_homography, config.val_seed, size=config.size)
    return sets


def make_loftr_validate(config: LoftrTaskConfig, pair_sets: dict[str, list[Pair]] | None = None):
    """`validate(model, step) -> {metric: float}`: match quality (precision at 3 px, matches and correct
    matches per pair, pose AUC on rendered pairs) of each held-out set, keys `<set>_<figure>`."""
    from onepose_jax.eval.match_quality import evaluate_matchers
    from onepose_jax.pose.matchers import loftr_matcher

    sets = validation_pairs(config) if pair_sets is None else pair_sets

    def validate(model, step):
        report = evaluate_matchers({"loftr": loftr_matcher(model)}, sets)
        out = {}
        for name, figures in report["results"]["loftr"].items():
            for k, v in figures.items():
                if k in ("n_pairs", "n_pose_pairs", "seconds_per_pair") or v is None:
                    continue
                out[f"{name}_{k.replace('@', '')}"] = float(v)
            recs = report["per_pair"]["loftr"][name]
            out[f"{name}_correct_per_pair"] = float(np.mean([r["n_correct"] for r in recs])) if recs else 0.0
        return out

    return validate


def default_best_metric(config: LoftrTaskConfig) -> str:
    """The validation figure that picks the best checkpoint: correct matches per held-out rendered pair
    (homography pairs without val captures); it rewards both precision and the number of matches."""
    return "rendered_correct_per_pair" if config.val_captures and config.val_rendered else "homography_correct_per_pair"
