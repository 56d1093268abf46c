"""LoFTR 2D-2D matcher (official outdoor and OnePose++'s SfM variant), NHWC, fixed-size outputs (SPEC 2.0-2.4).

Stages are separate methods (`features`, `coarse`, `match_coarse`, `fine`) so a trainer can take the
confidence matrix and the fine expectation at given (ground-truth) matches; `__call__` chains them,
`match_coarse_only` is the SfM coarse matching mode, `refine` the SfM "refine given coarse matches" mode.
Image masks (LoFTR's zero-padded MegaDepth inputs) are not supported.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import nnx
from jaxtyping import Array, Float
from onepose_jax.nets.backbone import ResNetFPN
from onepose_jax.nets.coarse_head import cell_corners as _cell_corners
from onepose_jax.nets.coarse_head import check_scale, confidence, select_matches, select_matches_from_features
from onepose_jax.nets.configs import LoFTRConfig
from onepose_jax.nets.transformer import LocalFeatureTransformer
from onepose_jax.ops.encoding import sine_position_encoding
from onepose_jax.ops.fine import fine_expectation, gather_windows, gather_windows_stacked
from onepose_jax.ops.matching import border_mask
from onepose_jax.ops.sampling import sample_bilinear, sample_nearest

_KAIMING_FAN_OUT = nnx.initializers.variance_scaling(2.0, "fan_out", "normal")


class BackboneFeatures(NamedTuple):
    """Backbone maps (before PE/transformer): coarse0/1 [B, H/8, W/8, Cc], fine0/1 [B, H/2, W/2, Cf]."""

    coarse0: jax.Array
    coarse1: jax.Array
    fine0: jax.Array
    fine1: jax.Array


class CoarseStage(NamedTuple):
    """Transformed coarse tokens feat_c0 [B, L0, Cc], feat_c1 [B, L1, Cc] and conf_matrix [B, L0, L1]."""

    feat_c0: jax.Array
    feat_c1: jax.Array
    conf_matrix: jax.Array


class CoarseMatches(NamedTuple):
    """Fixed-size coarse matches: ids int32 [B, K] (image0 / image1 cells), mconf, valid [B, K], num [B],
    mkpts0_c / mkpts1_c [B, K, 2] (x, y) pixels (cell corners, no +0.5), conf_matrix [B, L0, L1] (None from
    `LoFTR.coarse_matches_from_tokens`, which does not build it)."""

    i_ids: jax.Array
    j_ids: jax.Array
    mconf: jax.Array
    valid: jax.Array
    num: jax.Array
    mkpts0_c: jax.Array
    mkpts1_c: jax.Array
    conf_matrix: jax.Array | None


class FineStage(NamedTuple):
    """Fine windows after the fine transformer win0 / win1 [B, K, W*W, Cf] and expec_f [B, K, 3] (x, y, std)."""

    win0: jax.Array
    win1: jax.Array
    expec_f: jax.Array


class LoFTRMatches(NamedTuple):
    """Full LoFTR output: the CoarseMatches fields plus expec_f [B, K, 3], mkpts0_f = mkpts0_c and
    mkpts1_f = mkpts1_c + expec_f[..., :2] * (W//2) * (H/Hf) * scale1 [B, K, 2]. Invalid rows are zeros."""

    i_ids: jax.Array
    j_ids: jax.Array
    mconf: jax.Array
    valid: jax.Array
    num: jax.Array
    mkpts0_c: jax.Array
    mkpts1_c: jax.Array
    conf_matrix: jax.Array
    mkpts0_f: jax.Array
    mkpts1_f: jax.Array
    expec_f: jax.Array


class RefineResult(NamedTuple):
    """SfM refine mode (SPEC 2.4 step 2): clipped mkpts0_c / mkpts1_c [B, M, 2], their cells i_ids / j_ids
    int32 [B, M], mkpts0_f (= clipped mkpts0_c), refined mkpts1_f [B, M, 2], expec_f [B, M, 3], and backbone
    features sampled at mkpts0_f / mkpts1_f: feat_coarse0/1 [B, M, Cc] (nearest), feat_fine0/1 [B, M, Cf]
    (bilinear)."""

    mkpts0_c: jax.Array
    mkpts1_c: jax.Array
    i_ids: jax.Array
    j_ids: jax.Array
    mkpts0_f: jax.Array
    mkpts1_f: jax.Array
    expec_f: jax.Array
    feat_coarse0: jax.Array
    feat_coarse1: jax.Array
    feat_fine0: jax.Array
    feat_fine1: jax.Array


class FinePreprocess(nnx.Module):
    """Fine windows at matched cells, optionally merged with the coarse feature (`down_proj`, `merge_feat`)."""

    def __init__(self, config: LoFTRConfig, *, rngs: nnx.Rngs):
        self.window = config.fine_window_size
        self.concat = config.fine_concat_coarse_feat
        cc, cf = config.backbone.coarse_dim, config.backbone.fine_dim
        if self.concat:
            self.down_proj = nnx.Linear(cc, cf, kernel_init=_KAIMING_FAN_OUT, rngs=rngs)
            self.merge_feat = nnx.Linear(2 * cf, cf, kernel_init=_KAIMING_FAN_OUT, rngs=rngs)

    def __call__(self, fine0, fine1, ids0, ids1, grid_w0: int, grid_w1: int, feat_c0=None, feat_c1=None):
        """Windows [B, K, W*W, Cf] of fine0 at cells ids0 and of fine1 at ids1 (int [B, K]).

        fine0/1 [B, Hf, Wf, Cf]; stride Hf / Hc (= 4); feat_c0/1 [B, L, Cc] are needed when concatenating.
        """
        s0 = fine0.shape[2] // grid_w0
        s1 = fine1.shape[2] // grid_w1
        win0 = jax.vmap(lambda f, i: gather_windows(f, i, grid_w0, self.window, s0))(fine0, ids0)
        win1 = jax.vmap(lambda f, i: gather_windows(f, i, grid_w1, self.window, s1))(fine1, ids1)
        if not self.concat:
            return win0, win1
        if feat_c0 is None or feat_c1 is None:
            raise ValueError("fine_concat_coarse_feat=True needs the transformed coarse features feat_c0/feat_c1")
        take = jax.vmap(lambda f, i: f[i])
        c0 = self.down_proj(take(feat_c0, ids0))[:, :, None, :]
        c1 = self.down_proj(take(feat_c1, ids1))[:, :, None, :]
        win0 = self.merge_feat(jnp.concatenate([win0, jnp.broadcast_to(c0, win0.shape)], axis=-1))
        win1 = self.merge_feat(jnp.concatenate([win1, jnp.broadcast_to(c1, win1.shape)], axis=-1))
        return win0, win1


def _flat(x):
    """[B, h, w, C] -> [B, h*w, C] row-major (l = row * w + col)."""
    return x.reshape(x.shape[0], -1, x.shape[-1])


def _clip_and_cells(kpts, fine_hw, grid_hw):
    """Refine mode's keypoints clipped to x in [0, W-2], y in [0, H-2] (H, W = 2x the fine map) and their
    coarse cells, round-half-to-even(y / s) * Wc + round(x / s) with s = H / Hc."""
    h, w = fine_hw[0] * 2, fine_hw[1] * 2
    hc, wc = grid_hw
    lim = jnp.asarray([w - 2, h - 2], jnp.float32)
    kpts = jnp.clip(kpts.astype(jnp.float32), 0.0, lim)
    cell = jnp.round(kpts / jnp.float32(h / hc)).astype(jnp.int32)  # jnp.round: half to even
    return kpts, cell[..., 1] * wc + cell[..., 0]


class LoFTR(nnx.Module):
    """LoFTR: ResNet-FPN, PE, coarse transformer (sequential cross update), dual-softmax, fine 1/2 refinement.

    Attributes mirror the torch modules: backbone, loftr_coarse, fine_preprocess, loftr_fine.
    """

    def __init__(self, config: LoFTRConfig, *, rngs: nnx.Rngs):
        self.config = config
        self.backbone = ResNetFPN(config.backbone, rngs=rngs)
        self.loftr_coarse = LocalFeatureTransformer(config.coarse, simultaneous=False, rngs=rngs)
        self.fine_preprocess = FinePreprocess(config, rngs=rngs)
        self.loftr_fine = LocalFeatureTransformer(config.fine, simultaneous=False, rngs=rngs)

    def check_pair(self, image0, image1, scale0_xy=None, scale1_xy=None) -> None:
        """Raise ValueError naming the problem unless both images are [B, H, W, 1] (H, W multiples of 8) with
        the same B, and the scales are None or [B, 2]."""
        self.backbone.check_image(image0, "image0")
        self.backbone.check_image(image1, "image1")
        if image0.shape[0] != image1.shape[0]:
            raise ValueError(f"image0 and image1 batch sizes differ: {image0.shape[0]} vs {image1.shape[0]}")
        check_scale(scale0_xy, image0.shape[0], "scale0_xy")
        check_scale(scale1_xy, image0.shape[0], "scale1_xy")

    # -- stages ------------------------------------------------------------------------------------------
    def features(self, image0, image1, use_running_average: bool | None = None) -> BackboneFeatures:
        """Backbone maps of image0 [B, H0, W0, 1] and image1 [B, H1, W1, 1] (H, W multiples of 8).

        Equal-size pairs run as one batch of 2B, as the reference does (matters for training-mode BatchNorm).
        """
        self.check_pair(image0, image1)
        b = image0.shape[0]
        if image0.shape == image1.shape:
            c, f = self.backbone(jnp.concatenate([image0, image1], 0), use_running_average)
            return BackboneFeatures(c[:b], c[b:], f[:b], f[b:])
        c0, f0 = self.backbone(image0, use_running_average)
        c1, f1 = self.backbone(image1, use_running_average)
        return BackboneFeatures(c0, c1, f0, f1)

    def position_encoded(self, coarse):
        """coarse [B, h, w, Cc] + sine PE (SPEC 1.4, `temp_bug_fix` from the config), flattened to [B, h*w, Cc]."""
        _, h, w, c = coarse.shape
        pe = sine_position_encoding(c, h, w, temp_bug_fix=self.config.temp_bug_fix).astype(coarse.dtype)
        return _flat(coarse + pe[None])

    def coarse(self, feats: BackboneFeatures) -> CoarseStage:
        """PE + coarse transformer + dual-softmax confidence (temperature from the config)."""
        return self.coarse_from_tokens(self.coarse_tokens(feats.coarse0), self.coarse_tokens(feats.coarse1))

    def coarse_tokens(self, coarse) -> Float[Array, "B L C"]:
        """One image's part of `coarse`: its coarse map [B, h, w, Cc] position-encoded and through the coarse
        transformer's leading self layers, which see no other image. An SfM computes this once per image and
        matches each image against many others with `coarse_from_tokens`."""
        return self.loftr_coarse.self_layers(self.position_encoded(coarse))

    def coarse_from_tokens(self, tokens0, tokens1) -> CoarseStage:
        """The rest of `coarse` from two images' `coarse_tokens` [B, L, Cc]: the remaining layers and the
        dual-softmax confidence."""
        feat0, feat1 = self.loftr_coarse(tokens0, tokens1, start=self.loftr_coarse.num_leading_self)
        conf = confidence(feat0, feat1, self.config.match_coarse.temperature)
        return CoarseStage(feat0, feat1, conf)

    def match_coarse(
        self, conf_matrix, feats: BackboneFeatures, *, scale0_xy=None, scale1_xy=None,
        thr: float | Float[Array, ""] | None = None,
    ) -> CoarseMatches:
        """Threshold + border (all four sides of both images) + mutual NN on conf_matrix [B, L0, L1].

        scale0_xy / scale1_xy [B, 2]: (x, y) factors from the network input to original pixels (default 1).
        """
        elig0, elig1 = self._eligible(feats)
        m = select_matches(conf_matrix, self.config.match_coarse, elig0, elig1, thr)
        return self._coarse_matches(m, feats, scale0_xy, scale1_xy, conf_matrix)

    def coarse_matches_from_tokens(
        self, tokens0, tokens1, feats: BackboneFeatures, *, scale0_xy=None, scale1_xy=None,
        thr: float | Float[Array, ""] | None = None,
    ) -> CoarseMatches:
        """`match_coarse(coarse_from_tokens(tokens0, tokens1).conf_matrix, feats, ...)` without the confidence
        matrix (`nets.coarse_head.select_matches_from_features`; `conf_matrix` is None): the SfM's coarse stage.

        The same matches up to float32 rounding: see `ops.matching.dual_softmax_matches`. feats: read for its
        maps' shapes only (grid and image size).
        """
        feat0, feat1 = self.loftr_coarse(tokens0, tokens1, start=self.loftr_coarse.num_leading_self)
        elig0, elig1 = self._eligible(feats)
        m = select_matches_from_features(feat0, feat1, self.config.match_coarse, elig0, elig1, thr)
        return self._coarse_matches(m, feats, scale0_xy, scale1_xy, None)

    def _eligible(self, feats: BackboneFeatures):
        """The cells that may match (border mask, all four sides) of both images, [B, L0] and [B, L1]."""
        cfg = self.config.match_coarse
        b, h0, w0, _ = feats.coarse0.shape
        _, h1, w1, _ = feats.coarse1.shape
        return (jnp.broadcast_to(border_mask(h0, w0, cfg.border_rm), (b, h0 * w0)),
                jnp.broadcast_to(border_mask(h1, w1, cfg.border_rm), (b, h1 * w1)))

    def _coarse_matches(self, m, feats: BackboneFeatures, scale0_xy, scale1_xy, conf_matrix) -> CoarseMatches:
        """`CoarseMatches` of selected cells: their corner pixels in each image (scaled by scale*_xy [B, 2])."""
        b, h0, w0, _ = feats.coarse0.shape
        _, h1, w1, _ = feats.coarse1.shape
        check_scale(scale0_xy, b, "scale0_xy")
        check_scale(scale1_xy, b, "scale1_xy")
        img_h0 = feats.fine0.shape[1] * 2
        img_h1 = feats.fine1.shape[1] * 2
        k0 = _cell_corners(m.i_ids, w0, img_h0 / h0, scale0_xy)
        k1 = _cell_corners(m.j_ids, w1, img_h1 / h1, scale1_xy)
        v = m.valid[..., None]
        return CoarseMatches(m.i_ids, m.j_ids, m.mconf, m.valid, m.num, k0 * v, k1 * v, conf_matrix)

    def fine(self, feats: BackboneFeatures, i_ids, j_ids, stage: CoarseStage | None = None) -> FineStage:
        """Fine windows at cells i_ids / j_ids (int [B, K]), fine transformer, expectation on image1's window.

        `stage` (the transformed coarse tokens) is needed when the config concatenates coarse features.
        """
        w0, w1 = feats.coarse0.shape[2], feats.coarse1.shape[2]
        fc0, fc1 = (None, None) if stage is None else (stage.feat_c0, stage.feat_c1)
        win0, win1 = self.fine_preprocess(feats.fine0, feats.fine1, i_ids, j_ids, w0, w1, fc0, fc1)
        return self._fine_from_windows(win0, win1)

    def _fine_from_windows(self, win0, win1) -> FineStage:
        """Fine transformer on windows [B, K, WW, Cf] and the expectation of image1's window around the centre
        token of image0's."""
        win0, win1 = self.loftr_fine(win0, win1)
        ww = win0.shape[-2]
        expec = fine_expectation(win0[..., ww // 2, :].reshape(-1, win0.shape[-1]), win1.reshape(-1, ww, win1.shape[-1]))
        return FineStage(win0, win1, expec.reshape(*win0.shape[:2], 3))

    def fine_offset_px(self, feats: BackboneFeatures, expec_f, scale1_xy=None):
        """Pixel offset of image1's keypoint: expec_f[..., :2] * (W//2) * (H/Hf) * scale1 (SPEC 2.4)."""
        img_h1 = feats.fine1.shape[1] * 2
        factor = (self.config.fine_window_size // 2) * (img_h1 / feats.fine1.shape[1])
        off = expec_f[..., :2] * jnp.float32(factor)
        return off if scale1_xy is None else off * scale1_xy[:, None, :].astype(off.dtype)

    # -- modes ---------------------------------------------------------------------------------------------
    def match_coarse_only(
        self, image0, image1, *, scale0_xy=None, scale1_xy=None, thr: float | Float[Array, ""] | None = None
    ) -> CoarseMatches:
        """SfM coarse matching mode (SPEC 2.2): no fine stage; mkpts_f would equal mkpts_c."""
        self.check_pair(image0, image1, scale0_xy, scale1_xy)
        feats = self.features(image0, image1)
        stage = self.coarse(feats)
        return self.match_coarse(stage.conf_matrix, feats, scale0_xy=scale0_xy, scale1_xy=scale1_xy, thr=thr)

    def __call__(
        self, image0, image1, *, scale0_xy=None, scale1_xy=None, thr: float | Float[Array, ""] | None = None
    ) -> LoFTRMatches:
        """Full LoFTR matching of image0 [B, H0, W0, 1] with image1 [B, H1, W1, 1]; see LoFTRMatches."""
        self.check_pair(image0, image1, scale0_xy, scale1_xy)
        feats = self.features(image0, image1)
        stage = self.coarse(feats)
        cm = self.match_coarse(stage.conf_matrix, feats, scale0_xy=scale0_xy, scale1_xy=scale1_xy, thr=thr)
        fs = self.fine(feats, cm.i_ids, cm.j_ids, stage)
        v = cm.valid[..., None]
        expec = fs.expec_f * v
        mkpts1_f = (cm.mkpts1_c + self.fine_offset_px(feats, fs.expec_f, scale1_xy)) * v
        return LoFTRMatches(*cm, mkpts0_f=cm.mkpts0_c, mkpts1_f=mkpts1_f, expec_f=expec)

    def refine(self, image0, image1, mkpts0_c, mkpts1_c) -> RefineResult:
        """SfM refinement of given matches (SPEC 2.4 step 2; parity README quirks 9, 10).

        Args: image0 (reference view), image1 [B, H, W, 1]; mkpts0_c, mkpts1_c [B, M, 2] (x, y) pixels (COLMAP
        pixel-centre convention as the SfM feeds them). The coarse transformer is skipped; points are clipped to
        x in [0, W-2], y in [0, H-2]; cells = round-half-to-even(y/8) * Wc + round(x/8); only image1 moves.
        Rows are independent, so callers pad M to a fixed size (any points) and ignore the padded rows.
        """
        if self.config.fine_concat_coarse_feat:
            raise ValueError("refine mode needs fine_concat_coarse_feat=False (the SfM LoFTR config, e.g. LOFTR_SFM)")
        self.check_pair(image0, image1)
        b = image0.shape[0]
        for name, k in (("mkpts0_c", mkpts0_c), ("mkpts1_c", mkpts1_c)):
            if k.ndim != 3 or k.shape[0] != b or k.shape[-1] != 2:
                raise ValueError(f"{name} must be [B, M, 2] with B = {b}, got {tuple(k.shape)}")
        if mkpts0_c.shape != mkpts1_c.shape:
            raise ValueError(f"mkpts0_c and mkpts1_c shapes differ: {mkpts0_c.shape} vs {mkpts1_c.shape}")
        return self.refine_features(self.features(image0, image1), mkpts0_c, mkpts1_c)

    def refine_features(self, feats: BackboneFeatures, mkpts0_c, mkpts1_c) -> RefineResult:
        """`refine` on backbone maps computed beforehand (image sizes follow from the fine maps, 2x their
        size): the SfM computes each image's backbone once and refines all of its pairs from it."""
        if self.config.fine_concat_coarse_feat:
            raise ValueError("refine mode needs fine_concat_coarse_feat=False (the SfM LoFTR config, e.g. LOFTR_SFM)")

        k0, i_ids = _clip_and_cells(mkpts0_c, feats.fine0.shape[1:3], feats.coarse0.shape[1:3])
        k1, j_ids = _clip_and_cells(mkpts1_c, feats.fine1.shape[1:3], feats.coarse1.shape[1:3])
        fs = self.fine(feats, i_ids, j_ids)
        k1_f = k1 + self.fine_offset_px(feats, fs.expec_f)
        hw0 = (feats.fine0.shape[1] * 2, feats.fine0.shape[2] * 2)
        hw1 = (feats.fine1.shape[1] * 2, feats.fine1.shape[2] * 2)
        near = jax.vmap(sample_nearest, in_axes=(0, 0, None))
        bil = jax.vmap(sample_bilinear, in_axes=(0, 0, None))
        return RefineResult(
            k0, k1, i_ids, j_ids, k0, k1_f, fs.expec_f,
            near(feats.coarse0, k0, hw0), near(feats.coarse1, k1_f, hw1),
            bil(feats.fine0, k0, hw0), bil(feats.fine1, k1_f, hw1),
        )

    def refine_stacked(self, fine_maps, grid_hw: tuple[int, int], image0_ids, mkpts0_c, image1_ids, mkpts1_c
                       ) -> Float[Array, "M 2"]:
        """`refine_features`'s mkpts1_f for many image pairs in one call, from a stack of fine maps.

        Row m refines mkpts1_c[m] (image image1_ids[m]) around mkpts0_c[m] (image image0_ids[m]) with the
        same clipping, cells and windows as `refine`; the SfM fine stage puts all of its observations, of all
        pairs, through this in a few padded calls. Args: fine_maps [N, Hf, Wf, Cf], every image's fine map
        (`sfm.features.backbone_maps`); grid_hw the coarse grid (Hc, Wc) of those images; image0_ids,
        image1_ids int [M] in [0, N); mkpts0_c, mkpts1_c [M, 2] (x, y) pixels. Returns mkpts1_f [M, 2].
        Rows are independent: pad M with any rows and ignore them.
        """
        if self.config.fine_concat_coarse_feat:
            raise ValueError("refine mode needs fine_concat_coarse_feat=False (the SfM LoFTR config, e.g. LOFTR_SFM)")
        m = mkpts0_c.shape[0]
        for name, a, shape in (("image0_ids", image0_ids, (m,)), ("image1_ids", image1_ids, (m,)),
                               ("mkpts0_c", mkpts0_c, (m, 2)), ("mkpts1_c", mkpts1_c, (m, 2))):
            if tuple(a.shape) != shape:
                raise ValueError(f"{name} must have shape {list(shape)} (M = len(mkpts0_c)), got {list(a.shape)}")
        fine_hw = fine_maps.shape[1:3]
        hc, wc = grid_hw
        stride = fine_hw[1] // wc
        if stride * wc != fine_hw[1] or stride * hc != fine_hw[0]:
            raise ValueError(f"grid_hw {tuple(grid_hw)} does not divide the fine maps' {tuple(fine_hw)}")
        k0, i_ids = _clip_and_cells(mkpts0_c, fine_hw, grid_hw)
        k1, j_ids = _clip_and_cells(mkpts1_c, fine_hw, grid_hw)
        win = self.config.fine_window_size
        win0 = gather_windows_stacked(fine_maps, image0_ids, i_ids, wc, win, stride)
        win1 = gather_windows_stacked(fine_maps, image1_ids, j_ids, wc, win, stride)
        expec = self._fine_from_windows(win0[None], win1[None]).expec_f[0]
        return k1 + expec[:, :2] * jnp.float32((win // 2) * 2)  # fine_offset_px: the fine map is 1/2 scale
