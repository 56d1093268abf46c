"""Training task of the OnePose++ 2D-3D matcher (SPEC 3): focal loss (alpha 0.5, gamma 2) on the [N, L]
confidence matrix plus 0.25 x fine l2_with_std at GT matches, on samples built from rendered captures.

A sample is one query view (an object-centric crop of any frame) and its object's point cloud. The point cloud
stands in for the SfM model (wired for smoke runs; the full SfM-backed data is a later step): grid points of
the reference views (frames of the object's first sequence) back-projected with the rendered depth, and, as
the SfM's averaged features (SPEC 2.5), the LoFTR backbone maps sampled at each point's projection in every
reference view that sees it (coarse nearest, fine bilinear, as `LoFTR.refine`), averaged over those views.
Points the query sees (depth test) form its 2D-3D assignment (`observed` in `train.supervision_3d`).
Point clouds are cut to `max_points` (a seeded subset) and padded with a `valid3d` mask.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from onepose_jax.ops.losses import ONEPOSE_PLUS_FOCAL, fine_l2_with_std_loss, focal_loss
from onepose_jax.train.loftr_task import sample_gt_matches
from onepose_jax.train.supervision_3d import Supervision3DConfig, supervision_3d


@dataclass(frozen=True)
class MatcherTaskConfig:
    """captures: rendered object folders; loftr: the LoFTR whose backbone gives the point features (a shipped
    name of `nets.pretrained`, a saved model folder, or "random" for a seeded random `loftr_preset`, for
    smoke tests); size: query / reference crop side; ref_every: every k-th frame of the first sequence is a
    reference view; grid_stride: pixel spacing of the back-projected grid points; max_points: points per
    object (cut or padded); num_fine: GT matches per query supervising the fine stage; fine_weight: 0.25
    (SPEC 3); visibility_rel: relative depth margin of the visibility tests; init_backbone: start the
    matcher's backbone from the LoFTR's (as OnePose++ does from LoFTR_wsize9); data_seed: point subsets."""

    captures: tuple[str, ...] = ()
    loftr: str = "loftr_sfm_tiny"
    loftr_preset: str = "loftr_sfm_tiny"
    size: int = 256
    ref_every: int = 2
    grid_stride: int = 16
    max_points: int = 1024
    num_fine: int = 128
    fine_weight: float = 0.25
    visibility_rel: float = 0.03
    init_backbone: bool = True
    data_seed: int = 0

    def __post_init__(self) -> None:
        if self.size % 8 or self.size < 16:
            raise ValueError(f"MatcherTaskConfig.size must be a multiple of 8 >= 16, got {self.size}")
        for name in ("ref_every", "grid_stride", "max_points", "num_fine"):
            if getattr(self, name) < 1:
                raise ValueError(f"MatcherTaskConfig.{name} must be >= 1, got {getattr(self, name)}")


def matcher_loss(model: nnx.Module, batch: dict, key: jax.Array, config: MatcherTaskConfig):
    """OnePose++ training loss of one micro-batch (keys of `MatcherSamples.load`, leading B).

    model: `nets.matcher.OnePosePlusMatcher` in train mode. Returns (loss_c + fine_weight * loss_f, terms
    loss_c, loss_f, gt_per_query).
    """
    img = jnp.asarray(batch["image"], jnp.float32)[..., None]
    kp, dc, df = batch["keypoints3d"], batch["desc3d_coarse"], batch["desc3d_fine"]
    valid = jnp.asarray(batch["valid3d"], bool)
    coarse_map, fine_map = model.features(img)
    stage = model.coarse(coarse_map, model.encode_points(kp, dc, valid), valid)
    hw = tuple(img.shape[1:3])
    sup_cfg = Supervision3DConfig(fine_window=model.config.fine_window_size)
    sup = jax.vmap(lambda k, K, T, v, o: supervision_3d(k, K, T, hw, valid3d=v, observed=o, config=sup_cfg))(
        kp, batch["K"], batch["T_cam_obj"], valid, jnp.asarray(batch["observed"], bool))
    loss_c = focal_loss(stage.conf_matrix, sup.conf_matrix_gt.astype(jnp.int32),
                        **dataclasses.asdict(ONEPOSE_PLUS_FOCAL), valid0=valid)
    i_ids, slot_valid = sample_gt_matches(key, sup.matched, min(config.num_fine, kp.shape[1]))
    j_ids = jnp.take_along_axis(sup.j_ids_gt, i_ids, axis=1)
    gt_f = jnp.take_along_axis(sup.expec_f_gt, i_ids[..., None], axis=1)
    expec = model.fine(fine_map, df, i_ids, j_ids, coarse_map.shape[2])
    loss_f = fine_l2_with_std_loss(expec.reshape(-1, 3), gt_f.reshape(-1, 2), slot_valid.reshape(-1))
    terms = {"loss_c": loss_c, "loss_f": loss_f,
             "gt_per_query": jnp.mean(jnp.sum(sup.matched, axis=1).astype(jnp.float32))}
    return loss_c + config.fine_weight * loss_f, terms


def make_matcher_loss(config: MatcherTaskConfig):
    """`loss_fn(model, batch, key)` of the trainer for `config`."""

    def loss_fn(model, batch, key):
        return matcher_loss(model, batch, key, config)

    return loss_fn


# ------------------------------------------------------------------------------------------------ models


def load_feature_loftr(name: str, preset: str = "loftr_sfm_tiny", seed: int = 0) -> nnx.Module:
    """The LoFTR giving point features: "random" (seeded `preset`), a saved model folder, or a shipped name."""
    if name == "random":
        from onepose_jax.nets import configs
        from onepose_jax.nets.loftr import LoFTR

        return LoFTR(getattr(configs, preset.upper()), rngs=nnx.Rngs(seed))
    if Path(name).is_dir():
        from onepose_jax.nets.checkpoint import load_model

        return load_model(name)[0]
    from onepose_jax.nets.pretrained import load_loftr

    return load_loftr(name)[0]


def init_backbone_from(matcher: nnx.Module, loftr: nnx.Module) -> None:
    """Copy the LoFTR backbone's parameters and BatchNorm statistics into the matcher's (same config)."""
    if matcher.config.backbone != loftr.config.backbone:
        raise ValueError(f"backbone configs differ: matcher {matcher.config.backbone} vs LoFTR {loftr.config.backbone}")
    nnx.update(matcher.backbone, nnx.state(loftr.backbone, nnx.Any(nnx.Param, nnx.BatchStat)))


@nnx.jit
def _backbone(model, images):
    return model.backbone(images, True)


# -------------------------------------------------------------------------------------------------- data


def _visible(X_obj, view, rel):
    """Projections [N, 2] of object points X_obj [N, 3] into a view and whether it sees them (depth test)."""
    T, K, depth = view["T_cam_obj"].astype(np.float64), view["K"].astype(np.float64), view["depth"]
    Xc = X_obj @ T[:3, :3].T + T[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (Xc @ K.T)[:, :2] / Xc[:, 2:3]
    h, w = depth.shape
    px = np.rint(np.nan_to_num(uv, nan=-1.0, posinf=-1.0, neginf=-1.0)).astype(np.int64)
    inside = (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h) & (Xc[:, 2] > 0)
    d = np.where(inside, depth[np.clip(px[:, 1], 0, h - 1), np.clip(px[:, 0], 0, w - 1)], 0.0)
    return uv, inside & (d > 0) & (np.abs(d - Xc[:, 2]) < rel * d)


class MatcherSamples:
    """DataSource of 2D-3D training samples from rendered captures (see the module docstring).

    capture_dirs: object folders with depth (data/synth); loftr: the feature LoFTR (eval mode is used).
    Sample k is query frame k of the list of (sequence, frame) over every sequence of every object.
    """

    def __init__(self, capture_dirs, loftr: nnx.Module, config: MatcherTaskConfig = MatcherTaskConfig()) -> None:
        from onepose_jax.data.onepose import read_object
        from onepose_jax.train.loftr_data import PairConfig, RenderedViews

        if not capture_dirs:
            raise ValueError("MatcherSamples needs at least one rendered object folder (--task.captures)")
        self.config = config
        self._pair_cfg = PairConfig(size=config.size, augment=None)
        self.objects = []  # (views, first sequence index, points, desc_c, desc_f)
        self.queries = []  # (object, sequence, frame)
        loftr.eval()
        for o, obj_dir in enumerate(capture_dirs):
            views = RenderedViews(read_object(obj_dir).sequence_dirs)
            self.objects.append((views, *self._object_model(views, loftr, np.random.default_rng([config.data_seed, o]))))
            for s, seq in enumerate(views.sequences):
                self.queries += [(o, s, i) for i in range(len(seq))]

    def _view(self, views, s, i):
        return views.view(s, i, self.config.size, False, np.random.default_rng(0), self._pair_cfg)

    def _object_model(self, views, loftr, rng):
        cfg = self.config
        refs = [self._view(views, 0, i) for i in range(0, len(views.sequences[0]), cfg.ref_every)]
        g = np.arange(cfg.grid_stride // 2, cfg.size, cfg.grid_stride, dtype=np.float64)
        grid = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
        pts = []
        for v in refs:
            d = v["depth"][grid[:, 1].astype(int), grid[:, 0].astype(int)].astype(np.float64)
            uv1 = np.concatenate([grid, np.ones_like(grid[:, :1])], 1)[d > 0] * d[d > 0, None]
            Xc = uv1 @ np.linalg.inv(v["K"].astype(np.float64)).T
            T = v["T_cam_obj"].astype(np.float64)
            pts.append((Xc - T[:3, 3]) @ T[:3, :3])  # R^T (Xc - t): camera -> object
        X = np.concatenate(pts)
        if len(X) > cfg.max_points:
            X = X[np.sort(rng.choice(len(X), cfg.max_points, replace=False))]
        images = jnp.asarray(np.stack([v["image"] for v in refs]))[..., None]
        coarse, fine = (np.asarray(a) for a in _backbone(loftr, images))
        from onepose_jax.ops.sampling import sample_bilinear, sample_nearest

        hw = (cfg.size, cfg.size)
        sum_c = np.zeros((len(X), coarse.shape[-1]))
        sum_f = np.zeros((len(X), fine.shape[-1]))
        count = np.zeros(len(X))
        for r, v in enumerate(refs):
            uv, vis = _visible(X, v, cfg.visibility_rel)
            uv = jnp.asarray(np.where(vis[:, None], uv, 0.0), jnp.float32)
            sum_c += vis[:, None] * np.asarray(sample_nearest(jnp.asarray(coarse[r]), uv, hw))
            sum_f += vis[:, None] * np.asarray(sample_bilinear(jnp.asarray(fine[r]), uv, hw))
            count += vis
        keep = count > 0
        n = np.maximum(count[keep], 1)[:, None]
        return (X[keep].astype(np.float32), (sum_c[keep] / n).astype(np.float32),
                (sum_f[keep] / n).astype(np.float32))

    def __len__(self) -> int:
        return len(self.queries)

    def load(self, indices: np.ndarray, seeds: np.ndarray) -> dict:
        """Samples `indices` [n] stacked: image [n, S, S], keypoints3d [n, P, 3], desc3d_coarse [n, P, Cc],
        desc3d_fine [n, P, Cf], valid3d / observed [n, P], K [n, 3, 3], T_cam_obj [n, 4, 4] (P = max_points)."""
        from onepose_jax.nets.points import pad_points

        out = []
        for k in np.asarray(indices):
            o, s, i = self.queries[int(k)]
            views, X, dc, df = self.objects[o]
            q = self._view(views, s, i)
            _, observed = _visible(X.astype(np.float64), q, self.config.visibility_rel)
            pad = pad_points(X, dc, df, self.config.max_points)
            obs = np.zeros(self.config.max_points, bool)
            obs[: len(X)] = observed
            out.append({"image": q["image"].astype(np.float32), "keypoints3d": pad.keypoints3d,
                        "desc3d_coarse": pad.desc3d_coarse, "desc3d_fine": pad.desc3d_fine, "valid3d": pad.valid,
                        "observed": obs, "K": q["K"].astype(np.float32),
                        "T_cam_obj": q["T_cam_obj"].astype(np.float32)})
        return {key: np.stack([x[key] for x in out]) for key in out[0]}


def make_matcher_data(config: MatcherTaskConfig, loftr: nnx.Module) -> MatcherSamples:
    """The matcher's DataSource over `config.captures` with point features from `loftr`."""
    return MatcherSamples(config.captures, loftr, config)
