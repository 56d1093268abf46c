"""sfm/gt_model.py and sfm/features.py: the ground-truth object model of a rendered capture."""

import numpy as np
import pytest
from onepose_jax.data.onepose import read_object
from onepose_jax.data.views import RenderedViews
from onepose_jax.nets.configs import LOFTR_SFM_TINY
from onepose_jax.nets.loftr import LoFTR
from onepose_jax.ops.geometry import project_points
from onepose_jax.sfm.features import average_features, backbone_maps
from onepose_jax.sfm.gt_model import GroundTruthModelConfig, ground_truth_model
from onepose_jax.sfm.object_model import ObjectModel

from ..nets._load import numpy_init

S = 64


@pytest.fixture(scope="module")
def model_and_views(cereal_capture):
    views = RenderedViews(read_object(cereal_capture).sequence_dirs)
    loftr = numpy_init(LoFTR, LOFTR_SFM_TINY, 0)  # seeded numpy weights: no per-shape init programs to compile
    cfg = GroundTruthModelConfig(ref_every=4, size=S, grid_stride=8, max_points=200)
    return ground_truth_model(views, loftr, cfg, provenance={"weights": "random"}), views, loftr, cfg


def test_points_lie_in_the_box_and_tracks_reproject(model_and_views, cereal_capture, tmp_path):
    from onepose_jax.data.onepose import read_box

    model, views, _, cfg = model_and_views
    assert isinstance(model, ObjectModel) and 50 < model.num_points <= 200
    assert model.provenance["builder"] == "ground-truth-depth" and model.provenance["weights"] == "random"
    box = read_box(cereal_capture)
    lo, hi = box.min(0), box.max(0)
    tol = cfg.box_margin + 1e-6  # the box filter keeps points within its margin of the box
    assert np.all((model.points >= lo - tol) & (model.points <= hi + tol))  # on the object, in metres
    assert model.track_lengths.min() >= 1 and model.track_lengths.mean() > 1.5  # most points seen twice or more
    # each observation is the point's projection into that reference frame's color/ crop
    seq = views.sequences[0]
    frame_ids = [seq.names.index(f.split("/")[-1].removesuffix(".png")) for f in model.frames]
    pts = model.points[model.obs_point()]
    for r, i in enumerate(frame_ids):
        rows = model.obs_frame == r
        uv = project_points(seq.K_crop[i], seq.T_cam_obj[i], pts[rows])
        np.testing.assert_allclose(uv, model.obs_xy[rows], atol=1e-3)
    # it survives a save / load unchanged
    back = ObjectModel.load(model.save(tmp_path / "gt"))
    np.testing.assert_array_equal(back.desc_fine, model.desc_fine)


def test_features_are_the_mean_over_each_track(model_and_views):
    model, views, loftr, cfg = model_and_views
    frames = list(range(0, len(views.sequences[0]), cfg.ref_every))
    refs = [views.view(0, i, S) for i in frames]
    coarse, fine = backbone_maps(loftr, np.stack([v["image"] for v in refs]))
    # one point by hand: its features at its projections in the views of its track, averaged
    n = int(np.argmax(model.track_lengths))
    rows = np.arange(model.track_start[n], model.track_start[n + 1])
    want_c = []
    for m in rows:
        v = refs[model.obs_frame[m]]
        uv = project_points(v["K"], v["T_cam_obj"], model.points[n : n + 1])[0]
        cell = np.rint(uv * (coarse.shape[2] - 1) / (S - 1)).astype(int)  # nearest cell, align_corners
        want_c.append(coarse[model.obs_frame[m], cell[1], cell[0]])
    np.testing.assert_allclose(model.desc_coarse[n], np.mean(want_c, 0), rtol=1e-5, atol=1e-5)
    # average_features: a point without observations gets zeros and count 0
    dc, df, count = average_features(coarse, fine, np.array([0, 0]), np.array([0, 1]),
                                     np.array([[10.0, 10.0], [20.0, 30.0]]), 2, (S, S))
    assert count.tolist() == [2, 0] and (dc[1] == 0).all() and (df[1] == 0).all() and np.abs(dc[0]).sum() > 0
