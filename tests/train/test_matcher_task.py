"""2D-3D ground truth (SPEC 3) against a literal numpy transcription, the matcher's training samples from a
rendered capture, the loss falling on a fixed batch, and `onepose train matcher` running."""

import dataclasses
import json

import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from onepose_jax.nets.configs import LOFTR_SFM_TINY, MATCHER_TINY
from onepose_jax.nets.loftr import LoFTR
from onepose_jax.nets.matcher import OnePosePlusMatcher
from onepose_jax.train.config import OptimConfig, TrainConfig
from onepose_jax.train.loop import Task, train
from onepose_jax.train.matcher_task import (
    MatcherSamples,
    MatcherTaskConfig,
    init_backbone_from,
    make_matcher_loss,
)
from onepose_jax.train.supervision_3d import Supervision3DConfig, supervision_3d

from ._fixed import FixedBatch, optimiser_flags

S = 64


def _reference_gt(X, K, T, hw, observed):
    """SPEC 3 step by step in numpy: project observed points, round to cells, drop outside, np.unique keeps
    the first point per cell."""
    h, w = hw
    pc = X @ T[:3, :3].T + T[:3, 3]
    p = pc @ K.T
    p = p[:, :2] / (p[:, 2:] + 1e-6)
    idx = np.nonzero(observed)[0]
    corner = np.round(p[idx] / 8) * 8
    inside = (corner[:, 0] >= 0) & (corner[:, 0] <= w - 1) & (corner[:, 1] >= 0) & (corner[:, 1] <= h - 1)
    idx, corner = idx[inside], corner[inside]
    _, first = np.unique(corner, axis=0, return_index=True)
    conf = np.zeros((len(X), (h // 8) * (w // 8)), bool)
    fine = {}
    for k in first:
        n = idx[k]
        j = int(corner[k, 1] // 8 * (w // 8) + corner[k, 0] // 8)
        conf[n, j] = True
        fine[n] = (p[n] - 8 * np.array([j % (w // 8), j // (w // 8)])) / 2 / 2
    return conf, fine, p


def test_supervision_3d_follows_the_reference_rules():
    rng = np.random.default_rng(0)
    hw = (48, 64)
    K = np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]])
    a = 0.3
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    T[:3, 3] = [0.05, -0.02, 1.0]
    # pixels spread beyond the image (some dropped) and many sharing cells (first one kept)
    uv = rng.uniform([-12, -12], [76, 60], (150, 2))
    uv[100:110] = uv[:10] + rng.uniform(-1, 1, (10, 2))  # later duplicates of earlier points' cells
    z = rng.uniform(0.5, 2.0, 150)
    Xc = np.concatenate([uv, np.ones((150, 1))], 1) @ np.linalg.inv(K).T * z[:, None]
    X = (Xc - T[:3, 3]) @ T[:3, :3]
    observed = rng.random(150) < 0.8
    valid = np.ones(150, bool)
    valid[140:] = False  # padding
    sup = supervision_3d(jnp.asarray(X), jnp.asarray(K), jnp.asarray(T), hw, valid3d=jnp.asarray(valid),
                         observed=jnp.asarray(observed), config=Supervision3DConfig())
    conf_ref, fine_ref, p_ref = _reference_gt(X, K, T, hw, observed & valid)
    conf = np.asarray(sup.conf_matrix_gt)
    assert conf.shape == (150, 48) and conf.dtype == bool
    np.testing.assert_array_equal(conf, conf_ref)
    assert conf.sum() > 20 and conf.sum(1).max() == 1 and conf.sum(0).max() == 1
    np.testing.assert_array_equal(np.asarray(sup.matched), conf_ref.any(1))
    np.testing.assert_array_equal(np.asarray(sup.j_ids_gt)[conf_ref.any(1)], conf_ref.argmax(1)[conf_ref.any(1)])
    np.testing.assert_allclose(np.asarray(sup.kpts2d), p_ref, rtol=1e-5, atol=1e-4)
    for n, target in fine_ref.items():
        np.testing.assert_allclose(np.asarray(sup.expec_f_gt)[n], target, atol=1e-4)
    assert np.abs(np.asarray(sup.expec_f_gt)).max() <= 1.0 + 1e-5  # inside the 5x5 window
    assert not np.asarray(sup.matched)[140:].any() and not np.asarray(sup.matched)[~observed].any()


def test_supervision_3d_drops_points_behind_the_camera_and_checks_shapes(unchecked):
    K = jnp.asarray([[50.0, 0, 32], [0, 50.0, 32], [0, 0, 1]])
    X = jnp.asarray([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]])
    sup = supervision_3d(X, K, jnp.eye(4), (64, 64))
    assert np.asarray(sup.matched).tolist() == [True, False]
    with pytest.raises(ValueError, match=r"keypoints3d must be \[N, 3\]"):
        supervision_3d(X[:, :2], K, jnp.eye(4), (64, 64))
    with pytest.raises(ValueError, match="observed must have shape"):
        supervision_3d(X, K, jnp.eye(4), (64, 64), observed=jnp.ones(3, bool))
    with pytest.raises(ValueError, match="4x4"):
        supervision_3d(X, K, jnp.eye(3), (64, 64))


def _capture_spec_config():
    from onepose_jax.data.synth import PRESETS, load_bundled

    spec = next(o.spec for o in load_bundled().objects if o.spec.name == "cereal")
    cfg = dataclasses.replace(PRESETS["tiny"], frames=8, test_frames=None, full_size=(200, 150), crop_size=96,
                              degrade=0.0)
    return spec, cfg


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    """One rendered object (two sequences of 8 frames, clean images) written by data/synth."""
    from onepose_jax.data.synth import render_capture

    spec, cfg = _capture_spec_config()
    out = tmp_path_factory.mktemp("cap") / "0002-cereal"
    render_capture(spec, out, seed=3, config=cfg)
    return out


@pytest.fixture(scope="module")
def relit(capture, tmp_path_factory):
    """A folder with two re-renders of the capture's reference sequence (`onepose render --relight 2`)."""
    from onepose_jax.data.synth import relight_capture

    spec, cfg = _capture_spec_config()
    root = tmp_path_factory.mktemp("relit")
    relight_capture(spec, root / capture.name, seed=3, variants=2, config=cfg)
    return root


def calibrated_loftr(capture, seed: int = 0) -> LoFTR:
    """A random tiny LoFTR whose BatchNorm statistics are those of the capture's crops, as a trained network's
    are (with the initial mean 0 / var 1 the deep features grow so large that the dual softmax saturates
    below the focal loss's 1e-6 clamp, where it has no gradient)."""
    import cv2
    from onepose_jax.data.onepose import read_object

    from ..nets._load import numpy_init

    loftr = numpy_init(LoFTR, LOFTR_SFM_TINY, seed)  # seeded numpy weights: no per-shape init programs to compile
    seq = read_object(capture).sequence(0)
    imgs = np.stack([cv2.resize(cv2.imread(str(p), cv2.IMREAD_GRAYSCALE), (S, S)) for p in seq.image_paths])
    for _, m in nnx.iter_modules(loftr):
        if isinstance(m, nnx.BatchNorm):
            m.momentum = 0.0  # one pass replaces the running statistics by the batch's
    loftr.train()
    nnx.jit(lambda backbone, x: backbone(x))(loftr.backbone, jnp.asarray(imgs[..., None] / 255.0, jnp.float32))
    loftr.eval()
    return loftr


TASK = MatcherTaskConfig(loftr="random", size=S, ref_every=2, grid_stride=8, max_points=128, num_fine=16, warp=False)


def test_samples_hold_a_padded_cloud_seen_by_the_query(capture):
    from ..nets._load import numpy_init

    loftr = numpy_init(LoFTR, LOFTR_SFM_TINY, 0)  # seeded numpy weights: no per-shape init programs to compile
    src = MatcherSamples([capture], loftr, TASK)
    assert len(src) == 16  # every frame of both sequences is a query
    b = src.load(np.array([0, 9]), np.zeros((2, 3), np.int64))
    assert b["image"].shape == (2, S, S) and b["keypoints3d"].shape == (2, 128, 3)
    assert b["desc3d_coarse"].shape == (2, 128, 96) and b["desc3d_fine"].shape == (2, 128, 32)
    n = int(b["valid3d"][0].sum())
    assert 40 < n <= 128 and (b["valid3d"][0] == b["valid3d"][1]).all()
    assert not b["observed"][:, n:].any() and b["observed"][:, :n].mean() > 0.2
    # observed points project into the query crop; features are finite and not all equal
    for k in range(2):
        X = b["keypoints3d"][k][b["observed"][k]]
        T, K = b["T_cam_obj"][k], b["K"][k]
        pc = X @ T[:3, :3].T + T[:3, 3]
        uv = (pc @ K.T)[:, :2] / (pc @ K.T)[:, 2:]
        assert (uv > -1).all() and (uv < S).all()
    assert np.isfinite(b["desc3d_coarse"]).all() and b["desc3d_coarse"][0, :n].std(0).mean() > 0



@pytest.fixture(scope="module")
def saved_model(capture, tmp_path_factory):
    """The capture's ground-truth model (features of a random LoFTR), saved: a model with tracks, as SfM writes."""
    from onepose_jax.data.onepose import read_object
    from onepose_jax.data.views import RenderedViews
    from onepose_jax.sfm.gt_model import GroundTruthModelConfig, ground_truth_model

    from ..nets._load import numpy_init

    views = RenderedViews(read_object(capture).sequence_dirs)
    model = ground_truth_model(views, numpy_init(LoFTR, LOFTR_SFM_TINY, 0),
                               GroundTruthModelConfig(ref_every=2, size=S, grid_stride=8, max_points=300))
    return model.save(tmp_path_factory.mktemp("model") / "cereal")


def test_sfm_mode_queries_the_model_images_with_their_tracks(capture, saved_model):
    from onepose_jax.sfm.object_model import ObjectModel

    model = ObjectModel.load(saved_model)
    most = max(len(model.observed_in(k)) for k in range(len(model.frames)))
    size = (most + model.num_points) // 2
    assert 0 < most < size < model.num_points  # more points than a sample holds: a subset per sample
    cfg = dataclasses.replace(TASK, models=(str(saved_model),), warp=False, max_points=size)
    src = MatcherSamples([capture], None, cfg)
    assert len(src) == len(model.frames) == 4  # the reference images (every 2nd frame of the first sequence)
    seeds = np.arange(12).reshape(4, 3)
    b = src.load(np.arange(4), seeds)
    for k in range(4):
        seen = model.observed_in(k)
        # every point the image observed is in the sample, flagged observed, and nothing else is
        rows = [int(np.flatnonzero((model.points == x).all(1))[0]) for x in b["keypoints3d"][k]]
        assert len(set(rows)) == size and b["valid3d"][k].all()
        assert set(np.asarray(rows)[b["observed"][k]]) == set(seen.tolist())
        # its GT pose is the frame's: the observed points project near the track's pixels (crop -> view)
        X = model.points[seen]
        T, K = b["T_cam_obj"][k], b["K"][k]
        pc = X @ T[:3, :3].T + T[:3, 3]
        uv = (pc @ K.T)[:, :2] / (pc @ K.T)[:, 2:]
        assert (uv > -1).all() and (uv < S).all()
    again = src.load(np.arange(4), seeds)
    np.testing.assert_array_equal(again["keypoints3d"], b["keypoints3d"])  # seeded subsets


def test_depth_mode_queries_every_frame_against_a_saved_model(capture, saved_model):
    """A saved model with --task.observed depth (queries from every sequence against a model of one: the
    "v2" run of nets/weights/README.md): every frame of every sequence is a query, and a point is observed exactly
    when the depth test of its view keeps it (catches tracks leaking in, or the wrong frame's depth)."""
    from onepose_jax.data.onepose import read_object
    from onepose_jax.data.views import RenderedViews
    from onepose_jax.ops.geometry import points_visible
    from onepose_jax.sfm.object_model import ObjectModel

    model = ObjectModel.load(saved_model)
    cfg = dataclasses.replace(TASK, models=(str(saved_model),), observed="depth", max_points=model.num_points)
    src = MatcherSamples([capture], None, cfg)
    assert len(src) == 16 > len(model.frames)  # both sequences' frames, not only the reference images
    views = RenderedViews(read_object(capture).sequence_dirs)
    b = src.load(np.array([3, 12]), np.zeros((2, 3), np.int64))
    for k, (s, i) in enumerate([(0, 3), (1, 4)]):
        q = views.view(s, i, S)
        np.testing.assert_array_equal(b["T_cam_obj"][k], q["T_cam_obj"].astype(np.float32))
        rows = [int(np.flatnonzero((model.points == x).all(1))[0]) for x in b["keypoints3d"][k]]
        seen = points_visible(model.points, q["T_cam_obj"], q["K"], q["depth"], rel_thr=cfg.visibility_rel)[1]
        np.testing.assert_array_equal(b["observed"][k], seen[rows])
        assert 0 < b["observed"][k].sum() < model.num_points


def test_relit_queries_are_the_frame_or_a_re_render_seeing_the_frame_tracks(capture, saved_model, relit, tmp_path):
    """--task.relit: a query is drawn from its frame and the frame's re-renders (all three reached), with the
    frame's pose, and sees the frame's tracks less what the re-render's depth test hides. Catches a re-render
    of another frame, tracks not restricted by an occluder, and re-renders never drawn."""
    import shutil

    import cv2
    from onepose_jax.data.onepose import read_object
    from onepose_jax.data.synth import relight_capture
    from onepose_jax.data.views import RenderedViews
    from onepose_jax.ops.geometry import points_visible
    from onepose_jax.sfm.object_model import ObjectModel

    k, i = 1, 2  # the second reference image is frame 2 (every 2nd frame)
    # an occluder in front of the left half of the first re-render's frame (its rendered posts stand beside
    # this small object): the depth maps say so
    shutil.copytree(relit, tmp_path / "relit")
    depth_png = tmp_path / "relit" / capture.name / "cereal-1-relit1" / "depth" / f"{i}.png"
    depth = cv2.imread(str(depth_png), cv2.IMREAD_UNCHANGED)
    depth[:, : depth.shape[1] // 2] = 500  # 5 cm from the camera
    cv2.imwrite(str(depth_png), depth)
    model = ObjectModel.load(saved_model)
    cfg = dataclasses.replace(TASK, models=(str(saved_model),), warp=False, max_points=model.num_points,
                              relit=(str(tmp_path / "relit"),))
    src = MatcherSamples([capture], None, cfg)
    assert len(src) == len(model.frames) == 4  # the same queries as without re-renders
    views = RenderedViews(read_object(capture).sequence_dirs)
    alt = RenderedViews(read_object(tmp_path / "relit" / capture.name).sequence_dirs)
    candidates = {"frame": views.view(0, i, S), "relit1": alt.view(0, i, S), "relit2": alt.view(1, i, S)}
    drawn = set()
    for seed in range(30):
        b = src.load(np.array([k]), np.array([[seed, 0, 0]]))
        which = [n for n, v in candidates.items() if np.array_equal(b["image"][0], v["image"].astype(np.float32))]
        assert len(which) == 1
        drawn.add(which[0])
        q = candidates[which[0]]
        np.testing.assert_array_equal(b["T_cam_obj"][0], candidates["frame"]["T_cam_obj"].astype(np.float32))
        expected = np.zeros(model.num_points, bool)
        expected[model.observed_in(k)] = True
        if which[0] != "frame":
            expected &= points_visible(model.points, q["T_cam_obj"], q["K"], q["depth"], rel_thr=cfg.visibility_rel)[1]
        np.testing.assert_array_equal(b["observed"][0], expected)  # max_points = all points, in model order
        assert expected.any()
        hidden = len(model.observed_in(k)) - int(expected.sum())
        assert (hidden > 0) == (which[0] == "relit1"), (which, hidden)
    assert drawn == set(candidates)
    plain = MatcherSamples([capture], None, dataclasses.replace(cfg, relit=()))
    np.testing.assert_array_equal(plain.load(np.array([k]), np.zeros((1, 3), np.int64))["image"][0],
                                  candidates["frame"]["image"].astype(np.float32))
    with pytest.raises(ValueError, match="needs --task.observed sfm"):
        MatcherSamples([capture], None, dataclasses.replace(cfg, observed="depth"))
    with pytest.raises(ValueError, match="no re-rendered sequence"):
        MatcherSamples([capture], None, dataclasses.replace(cfg, relit=(str(tmp_path),)))
    spec, render_cfg = _capture_spec_config()
    relight_capture(spec, tmp_path / "seed4" / capture.name, seed=4, variants=1, config=render_cfg)
    with pytest.raises(ValueError, match="poses or crop intrinsics differ"):
        MatcherSamples([capture], None, dataclasses.replace(cfg, relit=(str(tmp_path / "seed4"),)))


def test_moved_re_renders_are_queries_seeing_what_their_depth_test_keeps(capture, saved_model, tmp_path):
    """--task.relit with moved re-renders (`-moved<k>`, other viewpoints): a query drawn from one carries its
    own pose and crop intrinsics and sees the model points its own depth test keeps, not the frame's tracks.
    Catches the frame's pose or tracks used for a view from elsewhere, and a re-render that is not a turn of
    the reference cameras accepted as one."""
    from onepose_jax.data.onepose import read_object
    from onepose_jax.data.synth import relight_capture
    from onepose_jax.data.views import RenderedViews
    from onepose_jax.ops.geometry import points_visible
    from onepose_jax.sfm.object_model import ObjectModel

    spec, render_cfg = _capture_spec_config()
    relight_capture(spec, tmp_path / "moved" / capture.name, seed=3, variants=1, config=render_cfg, move_deg=20.0)
    model = ObjectModel.load(saved_model)
    cfg = dataclasses.replace(TASK, models=(str(saved_model),), warp=False, max_points=model.num_points,
                              relit=(str(tmp_path / "moved"),))
    src = MatcherSamples([capture], None, cfg)
    k, i = 1, 2  # the second reference image is frame 2
    frame = RenderedViews(read_object(capture).sequence_dirs).view(0, i, S)
    moved = RenderedViews(read_object(tmp_path / "moved" / capture.name).sequence_dirs).view(0, i, S)
    assert np.abs(moved["T_cam_obj"] - frame["T_cam_obj"]).max() > 1e-2
    tracks = np.zeros(model.num_points, bool)
    tracks[model.observed_in(k)] = True
    drawn = set()
    for seed in range(12):
        b = src.load(np.array([k]), np.array([[seed, 0, 0]]))
        q = moved if np.array_equal(b["image"][0], moved["image"].astype(np.float32)) else frame
        assert q is moved or np.array_equal(b["image"][0], frame["image"].astype(np.float32))
        drawn.add(id(q))
        np.testing.assert_array_equal(b["T_cam_obj"][0], q["T_cam_obj"].astype(np.float32))
        np.testing.assert_array_equal(b["K"][0], q["K"].astype(np.float32))
        expected = tracks if q is frame else \
            points_visible(model.points, q["T_cam_obj"], q["K"], q["depth"], rel_thr=cfg.visibility_rel)[1]
        np.testing.assert_array_equal(b["observed"][0], expected)
        if q is moved:
            assert expected.any() and (expected != tracks).any()
    assert drawn == {id(frame), id(moved)}
    # a "moved" folder whose cameras are not turns of the reference's (another seed's path) is refused
    relight_capture(spec, tmp_path / "seed4" / capture.name, seed=4, variants=1, config=render_cfg, move_deg=20.0)
    with pytest.raises(ValueError, match="not turned about the object's z axis"):
        MatcherSamples([capture], None, dataclasses.replace(cfg, relit=(str(tmp_path / "seed4"),)))


def test_warped_samples_and_random_padding(capture, saved_model):
    cfg = dataclasses.replace(TASK, models=(str(saved_model),), max_points=512, pad="random", warp=True)
    src = MatcherSamples([capture], None, cfg)
    assert len(src) == 8  # each reference image plain and warped
    b = src.load(np.array([2, 3]), np.array([[0, 0, 7], [0, 0, 7]]))
    plain, warped = (dict((key, v[k]) for key, v in b.items()) for k in (0, 1))
    np.testing.assert_array_equal(plain["T_cam_obj"], warped["T_cam_obj"])
    np.testing.assert_array_equal(plain["observed"], warped["observed"])
    assert np.abs(plain["K"] - warped["K"]).max() > 1e-3 and np.abs(plain["image"] - warped["image"]).max() > 0.1
    n = int(np.sum(~np.all(plain["desc3d_coarse"] == 1, axis=1)))  # the real points
    assert 0 < n < 512 and plain["valid3d"].all()  # the reference's padding: random points that look real
    pad = plain["keypoints3d"][n:]
    assert np.abs(pad).max() <= 0.5 and pad.std() > 0.1 and not plain["observed"][n:].any()
    assert (plain["desc3d_fine"][n:] == 1).all()


def test_point_rows_keep_every_observed_point():
    from onepose_jax.train.matcher_task import _point_rows

    rng = np.random.default_rng(0)
    observed = np.zeros(200, bool)
    observed[rng.choice(200, 30, replace=False)] = True
    rows = _point_rows(observed, 64, rng)
    assert len(rows) == len(set(rows.tolist())) == 64 and observed[rows].sum() == 30
    observed[:] = False
    observed[:100] = True
    rows = _point_rows(observed, 64, rng)
    assert len(set(rows.tolist())) == 64 and observed[rows].all()
    np.testing.assert_array_equal(_point_rows(observed[:50], 64, rng), np.arange(50))


def test_a_model_of_another_capture_is_refused(capture, saved_model, tmp_path, unchecked):
    from onepose_jax.sfm.object_model import ObjectModel

    model = ObjectModel.load(saved_model)
    other = dataclasses.replace(model, frames=tuple(f.replace("cereal-1", "duck-1") for f in model.frames))
    path = other.save(tmp_path / "other")
    with pytest.raises(ValueError, match=r"duck-1/color/.* is not a frame of .*0002-cereal"):
        MatcherSamples([capture], None, dataclasses.replace(TASK, models=(str(path),)))


# The fixed-batch check. A broken update (zero or wrong-sign gradients, lr 0, an update that is not applied)
# leaves both losses at their start or raises them; any working optimiser overfits two samples. Each loss is
# judged by its best value over the second half of the run, not by the last step: the fine loss oscillates
# near its minimum (by 10x from one step to the next), and how far the coarse loss falls depends on which GT
# entries the untrained dual softmax leaves above the focal loss's clamp, which float32 rounding decides
# (to 2.2 or to 5.2 from 6.7, with and without FMA).
MATCHER_STEPS = 30
# the loss-falls test's optimiser (a low lr, see there); test_cli_trains_the_matcher passes the same
LOSS_OPTIM = OptimConfig(lr=7e-4, schedule="constant", clip_norm=0.5)
FOCAL_CLAMP = 1e-6  # ops.losses.focal_loss clamps conf to [1e-6, 1 - 1e-6]
# working runs reach 0.03 to 0.05 x their start; lr 1e-9 stays at 0.78 x (the GT subset varies), ascent 3.7 x
FINE_FRACTION = 0.2


@pytest.mark.slow
def test_matcher_loss_falls_on_a_fixed_batch(capture, tmp_path):
    """Coarse loss: falls by more than one GT entry's share of the clamped focal loss,
    alpha (-log 1e-6) / (number of GT entries in the batch) (0.10 here; measured falls: 15 and 44 shares,
    without and with FMA; lr 1e-9: 0.00, gradient ascent: -2). The entries below the clamp have no
    gradient, so the coarse loss falls only by the share of those above it, which rounding decides: a
    fraction of its start is no fair criterion. Fine loss: falls below FINE_FRACTION of its start."""
    from onepose_jax.ops.losses import ONEPOSE_PLUS_FOCAL

    from ..nets._load import numpy_init

    loftr = calibrated_loftr(capture)
    batch = MatcherSamples([capture], loftr, TASK).load(np.array([1, 12]), np.zeros((2, 3), np.int64))
    model = numpy_init(OnePosePlusMatcher, MATCHER_TINY, seed=1)
    init_backbone_from(model, loftr)
    np.testing.assert_array_equal(np.asarray(model.backbone.conv1.kernel.get_value()),
                                  np.asarray(loftr.backbone.conv1.kernel.get_value()))
    # a low lr: the untrained dual softmax is saturated (GT entries below the 1e-6 clamp have no gradient),
    # and larger steps sharpen it further before the coarse loss can fall (docs/training.md)
    tcfg = TrainConfig(optim=LOSS_OPTIM, batch_size=2,
                       max_steps=MATCHER_STEPS, workdir=str(tmp_path / "run"), log_every=1, ckpt_every=1000,
                       progress=False, tensorboard=False, async_checkpointing=False)
    train(model, Task(make_matcher_loss(TASK), FixedBatch(batch)), tcfg)
    hist = [json.loads(s) for s in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    hist = [h for h in hist if "loss" in h]
    assert [h["step"] for h in hist] == list(range(1, MATCHER_STEPS + 1))
    first, late = hist[0], hist[MATCHER_STEPS // 2:]
    assert first["gt_per_query"] > 10
    share = ONEPOSE_PLUS_FOCAL.alpha * -np.log(FOCAL_CLAMP) / (len(batch["image"]) * first["gt_per_query"])
    best_c, best_f = min(h["loss_c"] for h in late), min(h["loss_f"] for h in late)
    print(f"\nloss_c {first['loss_c']:.4f} -> best of steps {late[0]['step']}-{MATCHER_STEPS} {best_c:.4f} "
          f"(fall {(first['loss_c'] - best_c) / share:.2f} GT shares of {share:.4f}); loss_f {first['loss_f']:.4f} "
          f"-> {best_f:.4f} ({best_f / first['loss_f']:.3f} x)")
    assert best_c < first["loss_c"] - share, (first, late)
    assert best_f < FINE_FRACTION * first["loss_f"], (first, late)


@pytest.mark.slow
def test_init_loads_every_parameter_of_a_saved_matcher_of_the_preset(tmp_path):
    from onepose_jax.cli.train import _load_init
    from onepose_jax.nets.checkpoint import save_model
    from onepose_jax.nets.configs import MATCHER

    from ..nets._load import numpy_init

    saved = numpy_init(OnePosePlusMatcher, MATCHER_TINY, seed=5)  # seeded numpy weights: no init programs
    save_model(tmp_path / "m", saved, MATCHER_TINY)
    init = _load_init(str(tmp_path / "m"), MATCHER_TINY, "matcher_tiny", "matcher")
    fresh = numpy_init(OnePosePlusMatcher, MATCHER_TINY, seed=0)
    assert not np.array_equal(np.asarray(fresh.backbone.conv1.kernel.get_value()),
                              np.asarray(saved.backbone.conv1.kernel.get_value()))  # the update has work to do
    nnx.update(fresh, nnx.state(init, nnx.Any(nnx.Param, nnx.BatchStat)))
    for a, b in zip(jax_leaves(nnx.state(fresh, nnx.Param)), jax_leaves(nnx.state(saved, nnx.Param)), strict=True):
        np.testing.assert_array_equal(a, b)
    assert _load_init(None, MATCHER_TINY, "matcher_tiny", "matcher") is None
    with pytest.raises(ValueError, match="different matcher config than --preset matcher"):
        _load_init(str(tmp_path / "m"), MATCHER, "matcher", "matcher")


def jax_leaves(tree):
    import jax

    return jax.tree_util.tree_leaves(tree)


def test_cli_trains_the_matcher(capture, saved_model, tmp_path, capsys):
    from onepose_jax.cli.train import run

    work = tmp_path / "m"
    # TASK and the optimiser of test_matcher_loss_falls_on_a_fixed_batch: the same step program, so this run
    # reads it from the persistent compilation cache (tests/conftest.py) instead of compiling it again
    assert not TASK.warp
    same_step = ["--task.captures", str(capture), "--task.loftr", TASK.loftr, "--task.size", str(TASK.size),
                 "--task.ref-every", str(TASK.ref_every), "--task.grid-stride", str(TASK.grid_stride),
                 "--task.max-points", str(TASK.max_points), "--task.num-fine", str(TASK.num_fine), "--task.no-warp",
                 *optimiser_flags(LOSS_OPTIM, batch_size=2)]
    argv = ["matcher", "--workdir", str(work), *same_step, "--max-steps", "2", "--ckpt-every", "1", "--log-every",
            "1", "--no-tensorboard", "--no-async-checkpointing", "--task.val-captures", str(capture),
            "--task.val-frames", "2", "--val-every", "2"]
    assert run(argv) == 0
    lines = [json.loads(s) for s in (work / "metrics.jsonl").read_text().splitlines()]
    assert [ln["step"] for ln in lines if "loss" in ln] == [1, 2]
    assert all(np.isfinite(ln["loss"]) for ln in lines if "loss" in ln)
    assert json.loads((work / "config.json").read_text())["extra"]["network"] == "matcher"
    # the held-out 2D-3D figures of step 2 (eval.match_2d3d), and the checkpoint ranked by them
    val = [ln for ln in lines if "val/val_correct_per_frame" in ln]
    assert [ln["step"] for ln in val] == [2]
    v = val[0]
    assert 0.0 <= v["val/val_precision"] <= 1.0 and v["val/val_matches_per_frame"] >= v["val/val_correct_per_frame"]
    assert v[f"val/val_correct_per_frame/{capture.name}"] == v["val/val_correct_per_frame"]
    assert run(["export", "--workdir", str(work), "--out", str(tmp_path / "best")]) == 0
    # a new run started from the exported matcher (--init): it records where it started
    more = tmp_path / "more"
    assert run(["matcher", "--workdir", str(more), "--init", str(tmp_path / "best"), *same_step, "--max-steps", "2",
                "--log-every", "1", "--no-tensorboard", "--no-async-checkpointing"]) == 0  # the same step program
    assert json.loads((more / "config.json").read_text())["extra"]["init"] == str(tmp_path / "best")
    # the exported matcher through `onepose evaluate-matcher` (the held-out figures' command)
    from onepose_jax.cli.main import main

    out = tmp_path / "eval"
    assert main(["evaluate-matcher", str(capture), "--models", str(saved_model), "--weights", str(tmp_path / "best"),
                 "--out", str(out), "--size", str(S), "--frames", "2", "--thr", "0", "--no-sift"]) == 0
    res = json.loads((out / "match_2d3d.json").read_text())
    assert res["objects"]["ours"][capture.name]["frames"] == 2 and "sha256:" in res["weights"]
    assert f"| {capture.name} | ours |" in capsys.readouterr().out
