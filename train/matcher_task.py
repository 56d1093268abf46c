"""Training task of the OnePose++ 2D-3D matcher (SPEC 3): focal loss (alpha 0.5, gamma 2) on the [N, L]
confidence matrix plus 0.25 x fine l2_with_std at GT matches, on samples built from rendered captures.

A sample is one query view (an object-centric crop of any frame) and its object's model (`sfm.ObjectModel`:
points and averaged backbone features). The model is read from a saved folder (e.g. written by SfM) or built
as the ground-truth model from the rendered depth (`sfm.gt_model`: grid points of the reference views
back-projected, features averaged over the views that see each point, SPEC 2.5). Points the query sees (the
one occlusion rule, `ops.geometry.points_visible`) form its 2D-3D assignment (`observed` in
`train.supervision_3d`). Point clouds are padded to `max_points` with a `valid3d` mask.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from onepose_jax.ops.files import require_at_least, require_image_side
from onepose_jax.ops.geometry import points_visible
from onepose_jax.ops.losses import ONEPOSE_PLUS_FOCAL, fine_l2_with_std_loss, focal_loss
from onepose_jax.train.loftr_task import sample_gt_matches
from onepose_jax.train.supervision_3d import Supervision3DConfig, supervision_3d


@dataclass(frozen=True)
class MatcherTaskConfig:
    """captures: rendered object folders (the query views); models: saved object model folders, one per capture
    (default: ground-truth models from the rendered depth, `sfm.gt_model`); loftr: the LoFTR whose backbone gives
    the point features of ground-truth models (a shipped
    name of `nets.pretrained`, a saved model folder, or "random" for a seeded random `loftr_preset`, for
    smoke tests); size: query / reference crop side; ref_every, grid_stride: the ground-truth model's reference
    views (every k-th frame of the first sequence) and grid spacing; max_points: points per object (a
    ground-truth model is cut to it, every model is padded to it); num_fine: GT matches per query supervising the fine stage; fine_weight: 0.25
    (SPEC 3); visibility_rel: relative depth margin of the visibility tests; init_backbone: start the
    matcher's backbone from the LoFTR's (as OnePose++ does from LoFTR_wsize9); data_seed: point subsets of
    ground-truth models."""

    captures: tuple[str, ...] = ()
    models: tuple[str, ...] = ()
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
        require_image_side(self)
        require_at_least(self, 1, "ref_every", "grid_stride", "max_points", "num_fine")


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

        return LoFTR(configs.preset(preset, configs.LoFTRConfig), rngs=nnx.Rngs(seed))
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


# -------------------------------------------------------------------------------------------------- data


class MatcherSamples:
    """DataSource of 2D-3D training samples: query views of rendered captures and their objects' models.

    capture_dirs: object folders with depth (data/synth), the query views; loftr: the feature LoFTR (eval
    mode) of ground-truth models. Each object's model is `config.models[o]` (a saved `sfm.ObjectModel`
    folder, e.g. from SfM) or, without models, the ground-truth model built from its rendered depth
    (`sfm.gt_model`). Sample k is query frame k of the list of (sequence, frame) over every sequence of
    every object; its `observed` points are those the query view sees (`ops.geometry.points_visible`).
    """

    def __init__(self, capture_dirs, loftr: nnx.Module, config: MatcherTaskConfig = MatcherTaskConfig()) -> None:
        from onepose_jax.data.onepose import read_object
        from onepose_jax.data.views import RenderedViews
        from onepose_jax.nets.points import pad_points
        from onepose_jax.sfm.gt_model import GroundTruthModelConfig, ground_truth_model
        from onepose_jax.sfm.object_model import ObjectModel

        if not capture_dirs:
            raise ValueError("MatcherSamples needs at least one rendered object folder (--task.captures)")
        if config.models and len(config.models) != len(capture_dirs):
            raise ValueError(f"--task.models names {len(config.models)} object models for {len(capture_dirs)} "
                             "captures: give one per capture, in the same order")
        self.config = config
        self.objects = []  # (views, ObjectModel, its PaddedPoints)
        self.queries = []  # (object, sequence, frame)
        for o, obj_dir in enumerate(capture_dirs):
            views = RenderedViews(read_object(obj_dir).sequence_dirs)
            if config.models:
                model = ObjectModel.load(config.models[o])
            else:
                gt_cfg = GroundTruthModelConfig(ref_every=config.ref_every, size=config.size,
                                                grid_stride=config.grid_stride, max_points=config.max_points,
                                                visibility_rel=config.visibility_rel, seed=(config.data_seed, o))
                model = ground_truth_model(views, loftr, gt_cfg)
            if model.num_points > config.max_points:
                raise ValueError(f"object model of {obj_dir} has {model.num_points} points, more than "
                                 f"max_points={config.max_points}")
            # padded once per object: every sample of the object shares the same cloud
            self.objects.append((views, model, pad_points(model.points, model.desc_coarse, model.desc_fine,
                                                          config.max_points)))
            for s, seq in enumerate(views.sequences):
                self.queries += [(o, s, i) for i in range(len(seq))]

    def __len__(self) -> int:
        return len(self.queries)

    def load(self, indices: np.ndarray, seeds: np.ndarray) -> dict:
        """Samples `indices` [n] stacked: image [n, S, S], keypoints3d [n, P, 3], desc3d_coarse [n, P, Cc],
        desc3d_fine [n, P, Cf], valid3d / observed [n, P], K [n, 3, 3], T_cam_obj [n, 4, 4] (P = max_points)."""
        out = []
        for k in np.asarray(indices):
            o, s, i = self.queries[int(k)]
            views, model, pad = self.objects[o]
            q = views.view(s, i, self.config.size)
            _, observed = points_visible(model.points, q["T_cam_obj"], q["K"], q["depth"],
                                         rel_thr=self.config.visibility_rel)
            obs = np.zeros(self.config.max_points, bool)
            obs[: model.num_points] = observed
            out.append({"image": q["image"].astype(np.float32), "keypoints3d": pad.keypoints3d,
                        "desc3d_coarse": pad.desc3d_coarse, "desc3d_fine": pad.desc3d_fine, "valid3d": pad.valid,
                        "observed": obs, "K": q["K"].astype(np.float32),
                        "T_cam_obj": q["T_cam_obj"].astype(np.float32)})
        return {key: np.stack([x[key] for x in out]) for key in out[0]}


def make_matcher_data(config: MatcherTaskConfig, loftr: nnx.Module) -> MatcherSamples:
    """The matcher's DataSource over `config.captures` with point features from `loftr`."""
    return MatcherSamples(config.captures, loftr, config)
