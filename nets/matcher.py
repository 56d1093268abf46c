"""OnePose++ 2D-3D matcher (`OnePosePlus_model`, SPEC 1.2-1.8), NHWC query, padded point clouds.

Inputs in our layout: query_image [B, H, W, 1]; keypoints3d [B, N, 3] (object frame); desc3d_coarse [B, N, Cc];
desc3d_fine [B, N, Cf]; valid3d [B, N] bool (False = padding, see `pad_points`). Padded points are excluded
from the xyz normalisation, attention, the dual softmax and matching, so they never change a real point's
result.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import nnx
from jaxtyping import Array, Float
from onepose_jax.nets.backbone import ResNetFPN
from onepose_jax.nets.coarse_head import (
    cell_corners,
    check_scale,
    confidence,
    select_matches,
    select_matches_from_features,
)
from onepose_jax.nets.configs import MatcherConfig
from onepose_jax.nets.points import PaddedPoints, pad_points, point_bucket
from onepose_jax.nets.transformer import LocalFeatureTransformer, ReLU
from onepose_jax.ops.encoding import instance_norm_channels, normalize_keypoints_3d, sine_position_encoding
from onepose_jax.ops.fine import fine_expectation, gather_windows
from onepose_jax.ops.matching import border_mask

__all__ = ["OnePosePlusMatcher", "MatcherOutput", "MatcherCoarseStage", "PaddedPoints", "pad_points", "point_bucket"]


def _torch_linear(cin: int, cout: int, rngs: nnx.Rngs, zero_bias: bool = False) -> nnx.Linear:
    """nn.Linear with torch's default init: weight and bias U(-1/sqrt(in), 1/sqrt(in))."""
    bound = 1.0 / cin**0.5

    def bias_init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return nnx.Linear(
        cin, cout, kernel_init=nnx.initializers.variance_scaling(1 / 3, "fan_in", "uniform"),
        bias_init=nnx.initializers.zeros if zero_bias else bias_init, rngs=rngs,
    )


class InstanceNorm(nnx.Module):
    """Per-point normalisation over channels (the reference's InstanceNorm1d on [B, N, C], SPEC 10.2)."""

    def __call__(self, x):
        return instance_norm_channels(x)


class KeypointEncoding(nnx.Module):
    """xyz MLP: (Linear, IN, ReLU) x len(hidden), then Linear to d_model (last bias initialised 0). Attr `encoder`."""

    def __init__(self, hidden: tuple[int, ...], d_model: int, *, rngs: nnx.Rngs):
        dims = (3, *hidden)
        mods = []
        for cin, cout in zip(dims[:-1], dims[1:], strict=True):
            mods += [_torch_linear(cin, cout, rngs), InstanceNorm(), ReLU()]
        mods.append(_torch_linear(dims[-1], d_model, rngs, zero_bias=True))
        self.encoder = nnx.List(mods)

    def __call__(self, kpts_normalized):
        """kpts_normalized [B, N, 3] -> [B, N, d_model]."""
        x = kpts_normalized
        for mod in self.encoder:
            x = mod(x)
        return x


class MatcherCoarseStage(NamedTuple):
    """Transformed desc3d [B, N, Cc], desc2d [B, L, Cc] (L = Hc*Wc row-major) and conf_matrix [B, N, L]."""

    desc3d: jax.Array
    desc2d: jax.Array
    conf_matrix: jax.Array


class MatcherOutput(NamedTuple):
    """Fixed-size 2D-3D matches: i_ids (3D point) / j_ids (query cell) int32 [B, K], mconf, valid [B, K],
    num [B], mkpts_3d [B, K, 3], mkpts_query_c / mkpts_query_f [B, K, 2] (x, y) query pixels, expec_f
    [B, K, 3], conf_matrix [B, N, L] (None from a call with conf_matrix=False). Invalid rows are zeros."""

    i_ids: jax.Array
    j_ids: jax.Array
    mconf: jax.Array
    valid: jax.Array
    num: jax.Array
    mkpts_3d: jax.Array
    mkpts_query_c: jax.Array
    mkpts_query_f: jax.Array
    expec_f: jax.Array
    conf_matrix: jax.Array | None


class OnePosePlusMatcher(nnx.Module):
    """OnePose++ 2D-3D matcher. Attributes mirror torch: backbone, kpt_3d_pos_encoding, loftr_coarse, loftr_fine."""

    def __init__(self, config: MatcherConfig, *, rngs: nnx.Rngs):
        self.config = config
        self.backbone = ResNetFPN(config.backbone, rngs=rngs)
        self.kpt_3d_pos_encoding = KeypointEncoding(config.keypoints_encoder, config.coarse.d_model, rngs=rngs)
        # both transformers update the two streams SIMULTANEOUSLY (SPEC 10.5)
        self.loftr_coarse = LocalFeatureTransformer(config.coarse, simultaneous=True, rngs=rngs)
        self.loftr_fine = LocalFeatureTransformer(config.fine, simultaneous=True, rngs=rngs)

    def check_inputs(self, query_image, keypoints3d, desc3d_coarse, desc3d_fine, valid3d=None, query_scale_xy=None):
        """Raise ValueError naming the first input whose shape does not fit (see the module docstring)."""
        self.backbone.check_image(query_image, "query_image")
        b = query_image.shape[0]
        if keypoints3d.ndim != 3 or keypoints3d.shape[-1] != 3:
            raise ValueError(f"keypoints3d must be [B, N, 3], got {tuple(keypoints3d.shape)}")
        if keypoints3d.shape[0] != b:
            raise ValueError(f"keypoints3d batch {keypoints3d.shape[0]} != query_image batch {b}")
        n = keypoints3d.shape[1]
        for name, x, c in (("desc3d_coarse", desc3d_coarse, self.config.coarse.d_model),
                           ("desc3d_fine", desc3d_fine, self.config.fine.d_model)):
            if x.ndim != 3 or tuple(x.shape) != (b, n, c):
                raise ValueError(f"{name} must be [B, N, C] = [{b}, {n}, {c}], got {tuple(x.shape)}")
        if valid3d is not None and (tuple(valid3d.shape) != (b, n) or valid3d.dtype != jnp.bool_):
            raise ValueError(f"valid3d must be bool [B, N] = [{b}, {n}], got {valid3d.dtype} {tuple(valid3d.shape)}")
        check_scale(query_scale_xy, b, "query_scale_xy")

    # -- stages ------------------------------------------------------------------------------------------
    def features(self, query_image, use_running_average: bool | None = None):
        """Backbone maps (coarse [B, H/8, W/8, Cc], fine [B, H/2, W/2, Cf]) of query_image [B, H, W, 1]."""
        self.backbone.check_image(query_image, "query_image")
        return self.backbone(query_image, use_running_average)

    def encode_points(self, keypoints3d, desc3d_coarse, valid3d=None):
        """desc3d_coarse [B, N, Cc] + xyz MLP of the normalised keypoints3d [B, N, 3] (SPEC 1.5)."""
        # at least float32 (float64 in a float64 run) whatever dtype the points arrive in
        kpts_n = normalize_keypoints_3d(keypoints3d.astype(jnp.promote_types(desc3d_coarse.dtype, jnp.float32)),
                                        valid3d)
        return desc3d_coarse + self.kpt_3d_pos_encoding(kpts_n)

    def coarse(self, coarse_map, desc3d, valid3d=None) -> MatcherCoarseStage:
        """PE on the query map (buggy by default, SPEC 10.1), coarse transformer, dual-softmax conf [B, N, L].

        coarse_map [B, Hc, Wc, Cc]; desc3d [B, N, Cc] (already xyz-encoded); valid3d [B, N] bool or None.
        """
        desc2d, desc3d = self.coarse_features(coarse_map, desc3d, valid3d)
        conf = confidence(desc3d, desc2d, self.config.match_coarse.temperature, valid3d, None)
        return MatcherCoarseStage(desc3d, desc2d, conf)

    def coarse_features(self, coarse_map, desc3d, valid3d=None):
        """`coarse` without the confidence: the transformed (desc2d [B, L, Cc], desc3d [B, N, Cc])."""
        _, h, w, c = coarse_map.shape
        pe = sine_position_encoding(c, h, w, temp_bug_fix=self.config.temp_bug_fix).astype(coarse_map.dtype)
        desc2d = (coarse_map + pe[None]).reshape(coarse_map.shape[0], h * w, c)
        return self.loftr_coarse(desc2d, desc3d, None, valid3d)

    def match_coarse(
        self, conf_matrix, grid_hw: tuple[int, int], valid3d=None, thr: float | Float[Array, ""] | None = None
    ):
        """Threshold, top/left-only border mask on the query grid (SPEC 10.4), padding mask, mutual NN."""
        return select_matches(conf_matrix, self.config.match_coarse, valid3d,
                              self._eligible(conf_matrix.shape[0], grid_hw), thr)

    def _eligible(self, b: int, grid_hw: tuple[int, int]):
        """The query cells that may match [B, L]: the top/left-only border mask (SPEC 10.4)."""
        cfg = self.config.match_coarse
        h, w = grid_hw
        return jnp.broadcast_to(border_mask(h, w, cfg.border_rm, top_left_only=cfg.border_top_left_only), (b, h * w))

    def fine(self, fine_map, desc3d_fine, i_ids, j_ids, grid_w: int):
        """Fine stage at matches (i_ids 3D point, j_ids query cell; int [B, K]) -> expec_f [B, K, 3].

        fine_map [B, Hf, Wf, Cf]: W x W windows (stride Wf / Wc) vs the single fine 3D token (SPEC 1.8).
        """
        window = self.config.fine_window_size
        stride = fine_map.shape[2] // grid_w
        win = jax.vmap(lambda f, j: gather_windows(f, j, grid_w, window, stride))(fine_map, j_ids)
        tok = jax.vmap(lambda d, i: d[i])(desc3d_fine, i_ids)[..., None, :]
        win, tok = self.loftr_fine(win, tok)
        ww, cf = win.shape[-2:]
        expec = fine_expectation(tok.reshape(-1, cf), win.reshape(-1, ww, cf))
        return expec.reshape(*i_ids.shape, 3)

    def __call__(
        self, query_image, keypoints3d, desc3d_coarse, desc3d_fine, valid3d=None, query_scale_xy=None,
        *, thr: float | Float[Array, ""] | None = None, conf_matrix: bool = True,
    ) -> MatcherOutput:
        """Match query_image against a (padded) point cloud; query_scale_xy [B, 2] maps network-input pixels
        to the original image as (x, y) factors (the reference's query_image_scale is (h, w): swap it).

        conf_matrix=False: for inference, the output's conf_matrix is None and, from
        `nets.coarse_head.BLOCKED_MIN_ENTRIES` entries on (large clouds, large queries), the matrix is not
        built at all (`nets.coarse_head.select_matches_from_features`: the same matches up to float32 rounding).
        """
        self.check_inputs(query_image, keypoints3d, desc3d_coarse, desc3d_fine, valid3d, query_scale_xy)
        coarse_map, fine_map = self.features(query_image)
        desc3d = self.encode_points(keypoints3d, desc3d_coarse, valid3d)
        _, hc, wc, _ = coarse_map.shape
        if conf_matrix:
            conf = self.coarse(coarse_map, desc3d, valid3d).conf_matrix
            m = self.match_coarse(conf, (hc, wc), valid3d, thr)
        else:
            conf = None
            desc2d, desc3d = self.coarse_features(coarse_map, desc3d, valid3d)
            m = select_matches_from_features(desc3d, desc2d, self.config.match_coarse, valid3d,
                                             self._eligible(desc2d.shape[0], (hc, wc)), thr, valid3d, None)
        img_h, hf = query_image.shape[1], fine_map.shape[1]
        v = m.valid[..., None]
        kq_c = cell_corners(m.j_ids, wc, img_h / hc, query_scale_xy) * v
        expec = self.fine(fine_map, desc3d_fine, m.i_ids, m.j_ids, wc) * v
        off = expec[..., :2] * jnp.float32((self.config.fine_window_size // 2) * (img_h / hf))
        if query_scale_xy is not None:
            off = off * query_scale_xy[:, None, :].astype(off.dtype)
        kpts3d = jax.vmap(lambda k, i: k[i])(keypoints3d, m.i_ids) * v
        return MatcherOutput(m.i_ids, m.j_ids, m.mconf, m.valid, m.num, kpts3d, kq_c, kq_c + off, expec, conf)
