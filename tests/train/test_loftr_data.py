"""2D-2D pairs (data.view_pairs.ViewPairs and the trainer's LoftrPairs): determinism, batches, exact geometry
of rendered views and of homography pairs, held-out photographs."""

import dataclasses
import functools

import cv2
import jax
import numpy as np
import pytest
from onepose_jax.data.homography import HomographyConfig, homography_pair, homography_to_planar, photo_gray
from onepose_jax.data.onepose import CaptureError
from onepose_jax.data.pair import BATCH_KEYS, Pair
from onepose_jax.data.view_pairs import PairConfig
from onepose_jax.ops.geometry import project_points, relative_pose, rotation_error_deg, warp_with_depth
from onepose_jax.train.augment import DEFAULT as DEFAULT_AUGMENT
from onepose_jax.train.loftr_data import LoftrPairs
from onepose_jax.train.supervision import DEFAULT as SUPERVISION
from onepose_jax.train.supervision import coarse_grid, coarse_supervision

S = 64
CFG = PairConfig(size=S, homography_prob=0.5, length=1000)


def _bilinear(img, pts):
    return cv2.remap(img, pts[:, 0:1].astype(np.float32), pts[:, 1:2].astype(np.float32), cv2.INTER_LINEAR)[:, 0]


def test_pairs_are_a_pure_function_of_seed_and_index(cereal_capture):
    a, b = LoftrPairs([cereal_capture], CFG, seed=7), LoftrPairs([cereal_capture], CFG, seed=7)
    kinds = set()
    for k in range(6):
        pa, pb = a.pair(k), b.pair(k)
        assert isinstance(pa, Pair) and pa.name == pb.name
        for key in BATCH_KEYS:
            np.testing.assert_array_equal(pa.arrays()[key], pb.arrays()[key])
        kinds.add(pa.is_homography)
    assert kinds == {True, False}  # both kinds drawn
    assert np.abs(a.pair(0).image0 - LoftrPairs([cereal_capture], CFG, seed=8).pair(0).image0).max() > 0


def test_batches_follow_the_trainer_order_and_resume_exactly(cereal_capture):
    src = LoftrPairs([cereal_capture], CFG, seed=0, augment=DEFAULT_AUGMENT)
    it = src.batches(seed=5, batch_size=2, start_step=0)
    first = [next(it) for _ in range(3)]
    step, resumed = next(src.batches(seed=5, batch_size=2, start_step=2))
    assert step == first[2][0] == 2
    assert tuple(resumed) == BATCH_KEYS
    for key in BATCH_KEYS:
        np.testing.assert_array_equal(resumed[key], first[2][1][key])
    b = first[0][1]
    assert b["image0"].shape == (2, S, S) and b["image0"].dtype == np.float32
    assert b["K0"].shape == (2, 3, 3) and b["T_cam1_obj"].shape == (2, 4, 4) and b["is_homography"].dtype == bool
    assert 0.0 <= b["image0"].min() and b["image1"].max() <= 1.0


@pytest.mark.parametrize("wide_prob", [0.0, 1.0])
def test_rendered_views_have_exact_geometry(cereal_capture, wide_prob):
    """Warping with the pair's depth, K and poses lands on the same content: of all shifts of the warp by
    multiples of half a pixel up to 1 px, the unshifted warp has the lowest photometric error."""
    cfg = dataclasses.replace(CFG, homography_prob=0.0, wide_prob=wide_prob)
    src = LoftrPairs([cereal_capture], cfg, seed=1)
    shifts = np.arange(-1.0, 1.01, 0.5)
    for k in range(3):
        p = src.pair(k)
        assert cfg.min_deg <= rotation_error_deg(p.T_cam0_obj[:3, :3], p.T_cam1_obj[:3, :3]) <= cfg.max_deg
        v, u = np.mgrid[4 : S - 4, 4 : S - 4]
        pts = np.stack([u.ravel(), v.ravel()], 1).astype(np.float64)
        w, valid = warp_with_depth(pts, p.depth0, p.K0, p.K1, p.T_cam1_cam0, p.depth1, rel_thr=0.05)
        valid &= (w[:, 0] > 3) & (w[:, 0] < S - 4) & (w[:, 1] > 3) & (w[:, 1] < S - 4)
        assert valid.mean() > 0.1
        i0 = p.image0[pts[valid, 1].astype(int), pts[valid, 0].astype(int)]
        err = np.array([[np.abs(_bilinear(p.image1, w[valid] + [dx, dy]) - i0).mean() for dx in shifts]
                        for dy in shifts])
        assert np.unravel_index(err.argmin(), err.shape) == (2, 2), (k, np.round(err, 3))


def test_object_centric_view_is_the_color_crop_with_scaled_intrinsics(cereal_capture):
    from onepose_jax.data.onepose import read_sequence

    seq = read_sequence(sorted(p for p in cereal_capture.iterdir() if p.is_dir())[0], extras=("depth",))
    src = LoftrPairs([seq.path], dataclasses.replace(CFG, homography_prob=0.0), seed=0)
    view = src.views.view(0, 3, S)
    crop = cv2.imread(str(seq.image_paths[3]), cv2.IMREAD_GRAYSCALE)
    r = S / crop.shape[0]
    # the box corners, projected with the view's K, land on the crop's box corners scaled by r (+ centre shift)
    from onepose_jax.data.onepose import read_box

    box = read_box(cereal_capture)
    np.testing.assert_allclose(project_points(view["K"], view["T_cam_obj"], box),
                               project_points(seq.K_crop[3], seq.T_cam_obj[3], box) * r + (r - 1) / 2, atol=1e-9)
    np.testing.assert_allclose(view["image"], cv2.resize(crop, (S, S), interpolation=cv2.INTER_AREA) / 255.0,
                               atol=1e-6)


def test_reference_crop_band_has_no_depth(cereal_capture):
    """The reference's crop is black above/below a wide box (SPEC 4): no GT there, depth elsewhere."""
    src = LoftrPairs([cereal_capture], dataclasses.replace(CFG, homography_prob=0.0), seed=0)
    banded = 0
    for i in range(16):
        view = src.views.view(0, i, S)
        band = view["image"].max(1) == 0
        inner = np.zeros(S, bool)
        inner[np.nonzero(~band)[0][2:-2]] = True  # rows clear of the band's interpolated edge
        assert (view["depth"][band] == 0).all() and (view["depth"][inner] > 0).mean() > 0.99
        banded += band.any()
    assert banded >= 3  # the check ran on crops that have a band


def _checkerboard(h=300, w=400, cell=16):
    v, u = np.mgrid[:h, :w]
    return (((u // cell) + (v // cell)) % 2).astype(np.float32)


def test_homography_gt_lands_on_the_same_checkerboard_square():
    rng = np.random.default_rng(0)
    cfg = HomographyConfig(patch=(0.9, 1.0), scale=(0.9, 1.1))  # little zoom: squares stay ~15 px
    p = homography_pair(_checkerboard(), rng, 128, cfg)
    H = p.H_0to1
    v, u = np.mgrid[2:126:3, 2:126:3]
    pts = np.stack([u.ravel(), v.ravel()], 1).astype(np.float64)
    i0 = p.image0[pts[:, 1].astype(int), pts[:, 0].astype(int)]
    q = np.c_[pts, np.ones(len(pts))] @ H.T
    w = q[:, :2] / q[:, 2:]
    ok = (w > 2).all(1) & (w < 125).all(1) & ((i0 < 0.05) | (i0 > 0.95))  # away from image 0's square edges
    agree = np.abs(_bilinear(p.image1, w[ok]) - i0[ok]) < 0.5
    assert ok.sum() > 300 and agree.mean() > 0.97
    # control: a warp one square (~15 px) off flips the colour almost everywhere
    flipped = np.abs(_bilinear(p.image1, w[ok] + [15.5, 0.0]) - i0[ok]) < 0.5
    assert flipped.mean() < 0.5


def test_planar_representation_reproduces_the_homography():
    rng = np.random.default_rng(4)
    for _ in range(5):
        p = homography_pair(_checkerboard(), rng, 96, HomographyConfig(max_angle_deg=90, perspective=0.15))
        H = p.H_0to1
        planar = homography_to_planar(H, 96)
        assert np.linalg.det(planar["T_cam1_obj"][:3, :3]) == pytest.approx(1.0)
        pts = rng.uniform(0, 95, (200, 2))
        q = np.c_[pts, np.ones(200)] @ H.T
        T10 = relative_pose(planar["T_cam1_obj"], planar["T_cam0_obj"])
        w, valid = warp_with_depth(pts, planar["depth0"], planar["K0"], planar["K1"], T10)
        np.testing.assert_allclose(w[valid], (q[:, :2] / q[:, 2:])[valid], atol=1e-6)
        # depth1 is the same plane seen from camera 1: warping back returns the start points
        inside = valid & (w > 0).all(1) & (w < 95).all(1)
        back, ok = warp_with_depth(np.rint(w[inside]), planar["depth1"], planar["K1"], planar["K0"],
                                   np.linalg.inv(T10))
        q_back = np.c_[np.rint(w[inside]), np.ones(inside.sum())] @ np.linalg.inv(H).T
        np.testing.assert_allclose(back[ok], (q_back[:, :2] / q_back[:, 2:])[ok], atol=1e-6)
        assert ok.all()


def test_supervision_on_homography_pairs_matches_the_homography():
    """train.supervision's depth GT, fed a homography pair as is, puts grid points where H does."""
    src = LoftrPairs((), dataclasses.replace(CFG, homography_prob=1.0), seed=2)
    p = src.pair(0)
    gt = jax.jit(functools.partial(coarse_supervision, config=dataclasses.replace(SUPERVISION, z_eps=0.0)))
    sup = gt(p.depth0, p.depth1, p.K0, p.K1, p.T_cam0_obj, p.T_cam1_obj)
    grid = np.asarray(coarse_grid((S, S), 8), np.float64)
    q = np.c_[grid, np.ones(len(grid))] @ p.H_0to1.T
    m = np.asarray(sup.matched0)
    assert m.sum() > 10
    np.testing.assert_allclose(np.asarray(sup.w_kpts0)[m], (q[:, :2] / q[:, 2:])[m], atol=2e-3)


def test_errors_name_the_problem(tmp_path, cereal_capture):
    seq = tmp_path / "seq"
    (seq / "color").mkdir(parents=True)
    with pytest.raises(CaptureError):
        LoftrPairs([seq], CFG)
    with pytest.raises(ValueError, match="multiple of 8"):
        PairConfig(size=60)
    with pytest.raises(ValueError, match="no frame pairs"):
        LoftrPairs([cereal_capture], dataclasses.replace(CFG, min_deg=0.0, max_deg=1e-3))
    with pytest.raises(ValueError, match="index"):
        LoftrPairs((), CFG).pair(-1)


def test_evaluation_photos_are_held_out_from_every_training_input():
    """The held-out evaluation must not see pixels the shipped weights were trained on: the photographs of
    the evaluation homographies and the textures and backgrounds of the validation objects are disjoint
    from every training input (training homographies, training objects' textures and backgrounds)."""
    from onepose_jax.data.homography import EVAL_PHOTOS, TRAIN_PHOTOS
    from onepose_jax.data.objects import HELDOUT_PHOTO_LICENSES, PHOTO_LICENSES
    from onepose_jax.data.scenes import BACKDROP_PHOTOS, HELDOUT_BACKDROPS
    from onepose_jax.data.synth import PRESETS, for_split, load_bundled

    bundled = load_bundled("default")
    sets = (bundled, load_bundled("procedural"))  # the matcher's extra training objects too

    def textures(split):
        return {o.spec.texture.split(":", 1)[1] for b in sets for o in b.split(split) if ":" in o.spec.texture}

    config = PRESETS[bundled.preset]
    training = set(TRAIN_PHOTOS) | textures("train") | set(for_split(config, "train").backdrops)
    held_out = set(EVAL_PHOTOS) | textures("val") | set(for_split(config, "val").backdrops)
    assert training <= set(PHOTO_LICENSES) and held_out <= set(HELDOUT_PHOTO_LICENSES)
    assert not training & held_out
    assert set(for_split(config, "train").backdrops) == set(BACKDROP_PHOTOS)
    assert set(for_split(config, "val").backdrops) == set(HELDOUT_BACKDROPS)
    for name in EVAL_PHOTOS:  # each one is shipped with scikit-image and loads as a real photograph
        pair = homography_pair(photo_gray(name), np.random.default_rng(0), S, HomographyConfig())
        assert pair.image0.shape == (S, S) and pair.image0.std() > 0.02
