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
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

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
    the point features of ground-truth models (a shipped name of `nets.pretrained`, a saved model folder, or
    "random" for a seeded random `loftr_preset`, for smoke tests); size: query / reference crop side; ref_every,
    grid_stride: the ground-truth model's reference views (every k-th frame of the first sequence) and grid
    spacing; max_points: points per sample (a larger cloud keeps the query's observed points and a random
    subset of the others, as the reference does); num_fine: GT matches per query supervising the fine stage;
    fine_weight: 0.25 (SPEC 3); visibility_rel: relative depth margin of the visibility tests; init_backbone:
    start the matcher's backbone from the LoFTR's (as OnePose++ does from LoFTR_wsize9); data_seed: point
    subsets of ground-truth models.

    observed: which points a query sees. "sfm": the query is one of the model's reference images and sees the
    points whose tracks observe it (the reference's protocol, SPEC 3); "depth": every frame of every sequence
    is a query and sees the points the depth test keeps (`ops.geometry.points_visible`); "auto": "sfm" for
    saved models, "depth" for ground-truth models. warp: the reference's `train_image_warp_adapt` (twice the
    samples; each odd one is its query warped by a random homography, `data.homography.sample_homography_sap`,
    its K replaced by H K). pad: "mask" pads clouds with masked points (`valid3d`); "random" is the reference's
    padding with random points U(-0.5, 0.5)^3 m and descriptors of ones that the network sees as real (they
    also enter the point normalisation, so a cloud is normalised differently in training and at inference).
    relit: folders of re-rendered reference sequences (`onepose render --relight K`, `data.synth.relight_capture`):
    `<folder>/<capture folder name>/<sequence>-relit<k>` holds sequence `<sequence>`'s frames, same poses, under
    another background, lighting and occluder; `<sequence>-moved<k>` (`onepose render --relight K --move DEG`)
    the same under cameras turned about the object's vertical axis. In "sfm" mode each query is then drawn
    uniformly from its frame and the frame's re-renders; a re-render at the frame's pose sees the points of the
    frame's tracks less those its depth test hides (an occluder); a moved one, from another viewpoint, sees
    the points its depth test keeps (`ops.geometry.points_visible`). Captures without re-renders keep their own
    frames only.

    val_captures / val_models: held-out objects (and their saved models, one per capture; default: ground-truth
    models) whose test sequence validates: `val_frames` frames each, 2D-3D match precision at `val_px` under the
    true pose (`eval.match_2d3d`) with coarse threshold `val_thr` (None = the network config's)."""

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
    observed: Literal["auto", "sfm", "depth"] = "auto"
    warp: bool = True
    pad: Literal["mask", "random"] = "mask"
    relit: tuple[str, ...] = ()
    val_captures: tuple[str, ...] = ()
    val_models: tuple[str, ...] = ()
    val_frames: int = 8
    val_px: float = 3.0
    val_thr: float | None = None

    def __post_init__(self) -> None:
        require_image_side(self)
        require_at_least(self, 1, "ref_every", "grid_stride", "max_points", "num_fine", "val_frames")
        if self.val_models and len(self.val_models) != len(self.val_captures):
            raise ValueError(f"--task.val-models names {len(self.val_models)} object models for "
                             f"{len(self.val_captures)} validation captures: give one per capture, in the same order")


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
    from onepose_jax.nets.pretrained import load_network

    return load_network("loftr", name)[0] if Path(name).is_dir() else load_network("loftr", name=name)[0]


def init_backbone_from(matcher: nnx.Module, loftr: nnx.Module) -> None:
    """Copy the LoFTR backbone's parameters and BatchNorm statistics into the matcher's (same config)."""
    if matcher.config.backbone != loftr.config.backbone:
        raise ValueError(f"backbone configs differ: matcher {matcher.config.backbone} vs LoFTR {loftr.config.backbone}")
    nnx.update(matcher.backbone, nnx.state(loftr.backbone, nnx.Any(nnx.Param, nnx.BatchStat)))


# -------------------------------------------------------------------------------------------------- data


class MatcherSamples:
    """DataSource of 2D-3D training samples: query views of rendered captures and their objects' models.

    capture_dirs: object folders with depth (data/synth), the query views; loftr: the feature LoFTR (eval
    mode) of ground-truth models (None with saved models). Each object's model is `config.models[o]` (a saved `sfm.ObjectModel`
    folder, e.g. from SfM) or, without models, the ground-truth model built from its rendered depth
    (`sfm.gt_model`). The queries and the points each one sees follow `config.observed` (the model's reference
    images and their SfM tracks, or every frame and the depth test); with `config.warp` sample 2k is query k
    and sample 2k + 1 the same query under a random homography. Each sample's cloud has `max_points` rows:
    a larger model keeps the query's observed points and a seeded random subset of the others, a smaller one
    is padded (`config.pad`).
    """

    def __init__(self, capture_dirs, loftr: nnx.Module | None,
                 config: MatcherTaskConfig = MatcherTaskConfig()) -> None:
        from onepose_jax.data.onepose import read_object
        from onepose_jax.data.views import RenderedViews
        from onepose_jax.sfm.gt_model import GroundTruthModelConfig, ground_truth_model
        from onepose_jax.sfm.object_model import ObjectModel

        if loftr is None and not config.models:
            raise ValueError("ground-truth models need the feature LoFTR (or give saved models: --task.models)")
        if not capture_dirs:
            raise ValueError("MatcherSamples needs at least one rendered object folder (--task.captures)")
        if config.models and len(config.models) != len(capture_dirs):
            raise ValueError(f"--task.models names {len(config.models)} object models for {len(capture_dirs)} "
                             "captures: give one per capture, in the same order")
        self.config = config
        self.objects = []  # (views, ObjectModel)
        self.queries = []  # (object, sequence, frame, indices of the observed points or None: depth test)
        self.relit = []  # per object: {sequence: [(RenderedViews, sequence) re-rendering it]}
        mode = config.observed if config.observed != "auto" else ("sfm" if config.models else "depth")
        if config.relit and mode != "sfm":
            raise ValueError("--task.relit re-renders the model's reference images: it needs --task.observed sfm")
        for o, obj_dir in enumerate(capture_dirs):
            capture = read_object(obj_dir)
            views = RenderedViews(capture.sequence_dirs)
            if config.models:
                model = ObjectModel.load(config.models[o])
            else:
                gt_cfg = GroundTruthModelConfig(ref_every=config.ref_every, size=config.size,
                                                grid_stride=config.grid_stride, max_points=config.max_points,
                                                visibility_rel=config.visibility_rel, seed=(config.data_seed, o))
                model = ground_truth_model(views, loftr, gt_cfg)
            self.objects.append((views, model))
            self.relit.append(_relit_sequences(capture.path.name, views, config.relit))
            if mode == "depth":
                for s, seq in enumerate(views.sequences):
                    self.queries += [(o, s, i, None) for i in range(len(seq))]
                continue
            where = {p.relative_to(capture.path).as_posix(): (s, i)
                     for s, seq in enumerate(views.sequences) for i, p in enumerate(seq.image_paths)}
            for f, name in enumerate(model.frames):
                if name not in where:
                    raise ValueError(f"object model {config.models[o] if config.models else obj_dir}: reference "
                                     f"image {name} is not a frame of {obj_dir} (a model of another capture?)")
                self.queries.append((o, *where[name], model.observed_in(f)))
            if not model.frames:
                raise ValueError(f"object model of {obj_dir} lists no reference images: --task.observed sfm "
                                 "needs its tracks (use --task.observed depth)")
        if config.relit and not any(self.relit):
            raise ValueError(f"--task.relit {' '.join(config.relit)}: no re-rendered sequence of any of the "
                             f"{len(capture_dirs)} captures there (write them with onepose render --relight K)")

    def __len__(self) -> int:
        return len(self.queries) * (2 if self.config.warp else 1)

    def load(self, indices: np.ndarray, seeds: np.ndarray) -> dict:
        """Samples `indices` [n] stacked: image [n, S, S], keypoints3d [n, P, 3], desc3d_coarse [n, P, Cc],
        desc3d_fine [n, P, Cf], valid3d / observed [n, P], K [n, 3, 3], T_cam_obj [n, 4, 4] (P = max_points);
        seeds [n, ...] draw each sample's point subset, padding and homography."""
        out = [self._sample(int(k), np.random.default_rng(np.asarray(seed).reshape(-1).tolist()))
               for k, seed in zip(np.asarray(indices), np.asarray(seeds), strict=True)]
        return {key: np.stack([x[key] for x in out]) for key in out[0]}

    def _sample(self, k: int, rng: np.random.Generator) -> dict:
        from onepose_jax.data.homography import sample_homography_sap, warp_query

        cfg = self.config
        warped = cfg.warp and k % 2 == 1
        o, s, i, seen = self.queries[k // 2 if cfg.warp else k]
        views, model = self.objects[o]
        alts = self.relit[o].get(s, [])
        pick = int(rng.integers(len(alts) + 1)) if alts else 0  # no draw without re-renders: same samples
        q = views.view(s, i, cfg.size) if pick == 0 else alts[pick - 1][0].view(alts[pick - 1][1], i, cfg.size)
        moved = pick > 0 and alts[pick - 1][2]
        observed = np.zeros(model.num_points, bool)
        if seen is None or moved:  # the frame's tracks belong to another viewpoint than a moved re-render's
            observed = points_visible(model.points, q["T_cam_obj"], q["K"], q["depth"], rel_thr=cfg.visibility_rel)[1]
        else:
            observed[seen] = True
            if pick:  # the re-render's occluder may hide some of the frame's points
                observed &= points_visible(model.points, q["T_cam_obj"], q["K"], q["depth"],
                                           rel_thr=cfg.visibility_rel)[1]
        rows = _point_rows(observed, cfg.max_points, rng)
        pts, dc, df = model.points[rows], model.desc_coarse[rows], model.desc_fine[rows]
        obs = np.zeros(cfg.max_points, bool)
        obs[: len(rows)] = observed[rows]
        valid = np.zeros(cfg.max_points, bool)
        valid[: len(rows)] = True
        n_pad = cfg.max_points - len(rows)
        if cfg.pad == "random":  # the reference's: random points the network takes for real ones
            pad_pts, pad_val, valid[:] = rng.uniform(-0.5, 0.5, (n_pad, 3)), 1.0, True
        else:
            pad_pts, pad_val = np.zeros((n_pad, 3)), 0.0
        image, K = q["image"], q["K"]
        if warped:
            image, K = warp_query(image, K, sample_homography_sap(rng, *image.shape))
        return {"image": image.astype(np.float32),
                "keypoints3d": np.concatenate([pts, pad_pts]).astype(np.float32),
                "desc3d_coarse": np.concatenate([dc, np.full((n_pad, dc.shape[1]), pad_val)]).astype(np.float32),
                "desc3d_fine": np.concatenate([df, np.full((n_pad, df.shape[1]), pad_val)]).astype(np.float32),
                "valid3d": valid, "observed": obs, "K": K.astype(np.float32),
                "T_cam_obj": q["T_cam_obj"].astype(np.float32)}


def _relit_sequences(name: str, views, folders: Sequence[str]) -> dict[int, list]:
    """{sequence index of `views`: [(RenderedViews, sequence index, moved) of each re-render of it]} found in
    `folders` under the capture folder `name` (see `MatcherTaskConfig.relit`); a re-render must hold the same
    frames with the same poses and crop intrinsics (`-relit<k>`), or the same frames with each camera turned
    about the object's z axis only (`-moved<k>`: same translation, R_ref^T R a rotation about z), or
    ValueError names it."""
    from onepose_jax.data.onepose import read_object
    from onepose_jax.data.views import RenderedViews

    by_name = {seq.path.name: s for s, seq in enumerate(views.sequences)}
    out: dict[int, list] = {}
    for folder in folders:
        obj = Path(folder) / name
        if not obj.is_dir():
            continue
        relit = RenderedViews(read_object(obj).sequence_dirs)
        for j, seq in enumerate(relit.sequences):
            match = re.fullmatch(r"(.+)-(relit|moved)\d+", seq.path.name)
            if match is None or match[1] not in by_name:
                raise ValueError(f"{seq.path}: not a re-render (<sequence>-relit<k> or <sequence>-moved<k>) of a "
                                 f"sequence of capture {name}")
            ref = views.sequences[by_name[match[1]]]
            moved = match[2] == "moved"
            same = seq.names == ref.names and (_turned_about_z(ref.T_cam_obj, seq.T_cam_obj) if moved else (
                np.allclose(seq.T_cam_obj, ref.T_cam_obj, rtol=0, atol=1e-9)
                and np.allclose(seq.K_crop, ref.K_crop, rtol=0, atol=1e-9)))
            if not same:
                what = "frames or poses (not turned about the object's z axis)" if moved else \
                    "frames, poses or crop intrinsics"
                raise ValueError(f"{seq.path}: its {what} differ from {ref.path}'s: a re-render of another "
                                 "capture or seed?")
            out.setdefault(by_name[match[1]], []).append((relit, j, moved))
    return out


def _turned_about_z(T_ref: np.ndarray, T: np.ndarray) -> bool:
    """Whether each T_cam_obj of T is its T_ref turned about the object's z axis: T = T_ref @ [R_z 0; 0 1]."""
    if T.shape != T_ref.shape or not np.allclose(T[:, :3, 3], T_ref[:, :3, 3], rtol=0, atol=1e-9):
        return False
    rel = np.swapaxes(T_ref[:, :3, :3], 1, 2) @ T[:, :3, :3]
    return bool(np.allclose(rel[:, 2], [0, 0, 1], rtol=0, atol=1e-9)
                and np.allclose(rel[:, :, 2], [0, 0, 1], rtol=0, atol=1e-9))


def _point_rows(observed: np.ndarray, size: int, rng: np.random.Generator) -> np.ndarray:
    """Rows of a cloud for one sample of at most `size` points: all of them when they fit; otherwise every
    observed point (a random `size` of them when even those do not fit) and a random subset of the others,
    shuffled (the reference keeps the matched points and draws the rest with replacement; here without)."""
    n = len(observed)
    if n <= size:
        return np.arange(n)
    seen, other = np.flatnonzero(observed), np.flatnonzero(~observed)
    if len(seen) >= size:
        return rng.permutation(rng.choice(seen, size, replace=False))
    return rng.permutation(np.concatenate([seen, rng.choice(other, size - len(seen), replace=False)]))


def make_matcher_data(config: MatcherTaskConfig, loftr: nnx.Module) -> MatcherSamples:
    """The matcher's DataSource over `config.captures` with point features from `loftr`."""
    return MatcherSamples(config.captures, loftr, config)


# ------------------------------------------------------------------------------------------- validation


def validation_objects(config: MatcherTaskConfig, loftr: nnx.Module) -> list[tuple[str, object, list]]:
    """(name, object model, held-out queries) of each validation capture: its saved model (`val_models`) or
    its ground-truth model, and `val_frames` frames of its test (last) sequence (`eval.match_2d3d`)."""
    from onepose_jax.data.onepose import read_object
    from onepose_jax.data.views import RenderedViews
    from onepose_jax.eval.match_2d3d import heldout_queries
    from onepose_jax.sfm.gt_model import GroundTruthModelConfig, ground_truth_model
    from onepose_jax.sfm.object_model import ObjectModel

    out = []
    for o, cap in enumerate(config.val_captures):
        if config.val_models:
            model = ObjectModel.load(config.val_models[o])
        else:
            views = RenderedViews(read_object(cap).sequence_dirs[:1])
            model = ground_truth_model(views, loftr, GroundTruthModelConfig(
                ref_every=config.ref_every, size=config.size, grid_stride=config.grid_stride,
                max_points=config.max_points, visibility_rel=config.visibility_rel, seed=(config.data_seed, o)))
        out.append((Path(cap).name, model, heldout_queries(cap, config.val_frames, config.size)))
    return out


def make_matcher_validate(config: MatcherTaskConfig, loftr: nnx.Module, objects: list | None = None):
    """`validate(model, step) -> {metric: float}`: 2D-3D match quality on the held-out objects' test frames
    (`eval.match_2d3d`): `val_precision`, `val_matches_per_frame`, `val_correct_per_frame` over all objects
    and `val_correct_per_frame/<object>` each."""
    from onepose_jax.eval.match_2d3d import match_quality_2d3d
    from onepose_jax.pose.matchers import matcher_2d3d

    objs = validation_objects(config, loftr) if objects is None else objects
    if not objs:
        raise ValueError("matcher validation needs --task.val-captures (held-out rendered objects)")

    def validate(model, step):
        rows = []
        out = {}
        for name, obj_model, queries in objs:
            report = match_quality_2d3d(matcher_2d3d(model, obj_model, config.val_thr),
                                        queries, config.val_px)
            rows += report["per_frame"]
            out[f"val_correct_per_frame/{name}"] = report["summary"]["correct_per_frame"]
        n, c = sum(r["matches"] for r in rows), sum(r["correct"] for r in rows)
        out.update({"val_precision": c / n if n else 0.0, "val_matches_per_frame": n / len(rows),
                    "val_correct_per_frame": c / len(rows)})
        return out

    return validate

