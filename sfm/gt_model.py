"""A ground-truth object model from rendered depth: the model SfM would ideally produce, for training and tests.

Points are the grid points of reference views (every `ref_every`-th frame of one sequence, object-centric crops
at `size`) back-projected with the rendered depth into the object frame, kept inside the annotated box (the
SfM's box filter, `sfm.filters.inside_box`: rendered depth also covers the floor and the backdrop) and cut to
`max_points` (a seeded subset). Each point is observed in every reference view that sees it under the one occlusion rule
(`ops.geometry.points_visible`), and its features are the LoFTR backbone maps averaged over those
observations (`sfm.features`), as the SfM averages them (SPEC 2.5). Points no reference view sees are dropped.
Observations are stored in `color/` crop pixels, as SfM's tracks are.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from flax import nnx
from onepose_jax.data.crop import unresize_pixels
from onepose_jax.data.onepose import read_box
from onepose_jax.data.views import RenderedViews
from onepose_jax.ops.files import encode_config, require_at_least, require_image_side
from onepose_jax.ops.geometry import backproject, invert, points_visible, transform_points
from onepose_jax.sfm.features import average_features, backbone_maps
from onepose_jax.sfm.filters import inside_box
from onepose_jax.sfm.object_model import ObjectModel


@dataclass(frozen=True)
class GroundTruthModelConfig:
    """sequence: index of the reference sequence; ref_every: every k-th frame of it is a reference view; size:
    side of the views the backbone sees; grid_stride: pixel spacing of the back-projected grid points;
    max_points: cap on the points (a seeded subset); visibility_rel: relative depth margin of the occlusion
    rule; box_margin: metres the box is widened by (surface points of a box-shaped object lie on the box,
    up to the depth maps' 0.1 mm quantisation); seed: the subset's seed (`numpy.random.default_rng(list(seed))`)."""

    sequence: int = 0
    ref_every: int = 2
    size: int = 256
    grid_stride: int = 16
    max_points: int = 1024
    visibility_rel: float = 0.03
    box_margin: float = 2e-3
    seed: tuple[int, ...] = (0,)

    def __post_init__(self) -> None:
        require_image_side(self)
        require_at_least(self, 1, "ref_every", "grid_stride", "max_points")


def ground_truth_model(views: RenderedViews, loftr: nnx.Module,
                       config: GroundTruthModelConfig = GroundTruthModelConfig(),
                       provenance: dict | None = None) -> ObjectModel:
    """The ground-truth `ObjectModel` of the object of `views` (one object's rendered sequences) with features
    from `loftr`'s backbone (see the module docstring). `provenance` is added to the model's own."""
    cfg = config
    if not 0 <= cfg.sequence < len(views.sequences):
        raise ValueError(f"reference sequence {cfg.sequence} does not exist ({len(views.sequences)} sequences)")
    seq = views.sequences[cfg.sequence]
    frames = list(range(0, len(seq), cfg.ref_every))
    refs = [views.view(cfg.sequence, i, cfg.size) for i in frames]
    g = np.arange(cfg.grid_stride // 2, cfg.size, cfg.grid_stride, dtype=np.float64)
    grid = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    pts = []
    for v in refs:
        d = v["depth"][grid[:, 1].astype(int), grid[:, 0].astype(int)].astype(np.float64)
        cam = backproject(v["K"], grid[d > 0], d[d > 0])
        pts.append(transform_points(invert(v["T_cam_obj"]), cam))
    X = np.concatenate(pts)
    X = X[inside_box(X, read_box(seq.path.parent), margin=cfg.box_margin)]
    if len(X) == 0:
        raise ValueError(f"{seq.path}: no grid point of a reference view lies on the object (inside its box)")
    if len(X) > cfg.max_points:
        X = X[np.sort(np.random.default_rng(list(cfg.seed)).choice(len(X), cfg.max_points, replace=False))]
    obs_point, obs_frame, obs_xy = [], [], []
    for r, v in enumerate(refs):
        uv, seen = points_visible(X, v["T_cam_obj"], v["K"], v["depth"], rel_thr=cfg.visibility_rel)
        idx = np.nonzero(seen)[0]
        obs_point.append(idx)
        obs_frame.append(np.full(len(idx), r))
        obs_xy.append(uv[idx])
    obs_point, obs_frame, obs_xy = (np.concatenate(a) for a in (obs_point, obs_frame, obs_xy))
    coarse, fine = backbone_maps(loftr, np.stack([v["image"] for v in refs]))
    desc_c, desc_f, count = average_features(coarse, fine, obs_point, obs_frame, obs_xy, len(X),
                                             (cfg.size, cfg.size))
    keep = count > 0
    new_index = np.cumsum(keep) - 1
    rows = keep[obs_point]
    # observations in `color/` crop pixels: the view is the crop resized by r (`data.crop.resize_map`)
    r = np.array([v["K"][0, 0] / seq.K_crop[i][0, 0] for v, i in zip(refs, frames, strict=True)])[obs_frame[rows]]
    xy_crop = unresize_pixels(obs_xy[rows], r)
    names = [f"{seq.path.name}/color/{seq.names[i]}.png" for i in frames]
    prov = {"builder": "ground-truth-depth", "capture": str(seq.path.parent.resolve()), "side": int(cfg.size),
            "backbone": encode_config(loftr.config.backbone), "config": asdict(cfg), **(provenance or {})}
    return ObjectModel.from_observations(X[keep], desc_c[keep], desc_f[keep], new_index[obs_point[rows]],
                                         obs_frame[rows], xy_crop, frames=names, provenance=prov)
