"""Matching-quality protocol: oracle and random matchers, exact-geometry pose AUC, SIFT on real photographs."""

import dataclasses
import functools
import json

import cv2
import jax
import numpy as np
import pytest
from onepose_jax.data.pair import Pair
from onepose_jax.eval.match_quality import (
    error_auc,
    evaluate_matchers,
    evaluate_pair,
    heldout_pairs,
    homography_eval_pairs,
    match_errors,
    relative_pose_error,
    stereo_pairs,
    summarize,
    true_positions,
)
from onepose_jax.eval.sift import sift_matcher
from onepose_jax.ops.geometry import rotation_error_deg
from onepose_jax.train.supervision import DEFAULT as SUPERVISION
from onepose_jax.train.supervision import coarse_grid, coarse_supervision
from scipy.spatial.transform import Rotation


@pytest.fixture(scope="module")
def rendered(cereal_capture):
    return heldout_pairs([cereal_capture], 3, seed=0, size=64)


_gt = jax.jit(functools.partial(coarse_supervision,
                                config=dataclasses.replace(SUPERVISION, warped_depth_lookup="round")))


def _supervision_oracle(pair):
    """Matcher returning train.supervision's GT warps of the matched coarse grid points (the one depth warp run
    in JAX, through the trainer's GT with its loop-back check; same nearest-pixel lookup as the protocol)."""
    sup = _gt(pair.depth0, pair.depth1, pair.K0, pair.K1, pair.T_cam0_obj, pair.T_cam1_obj)
    m = np.asarray(sup.matched0)
    grid = np.asarray(coarse_grid(pair.depth0.shape, 8))
    return lambda a, b: (grid[m], np.asarray(sup.w_kpts0)[m], np.ones(int(m.sum())))


def test_heldout_pairs_are_rendered_and_in_the_angle_range(rendered, cereal_capture):
    for p in rendered:
        assert isinstance(p, Pair) and not p.is_homography
        assert 10.0 <= rotation_error_deg(p.T_cam0_obj[:3, :3], p.T_cam1_obj[:3, :3]) <= 40.0
    again = heldout_pairs([cereal_capture], 3, seed=0, size=64)
    np.testing.assert_array_equal(again[2].image1, rendered[2].image1)


def test_oracle_matcher_has_precision_one_and_random_matcher_is_low(rendered):
    rng = np.random.default_rng(0)

    def random_matcher(a, b):
        n = 300
        return rng.uniform(0, 63, (n, 2)), rng.uniform(0, 63, (n, 2)), np.ones(n)

    for p in rendered:
        oracle = evaluate_pair(_supervision_oracle(p), p)
        assert oracle["n_matches"] > 10 and oracle["precision"] == 1.0 and oracle["precision_strict"] == 1.0
        assert evaluate_pair(random_matcher, p)["precision"] < 0.1

        exact = _supervision_oracle(p)

        def shifted(a, b, exact=exact):  # every match 2 px off: right at 3 px, wrong at 1 px
            k0, k1, c = exact(a, b)
            return k0, k1 + np.array([2.0, 0.0]), c

        off = evaluate_pair(shifted, p)
        assert off["precision"] == 1.0 and off["precision_strict"] == 0.0


def test_unverifiable_matches_count_as_wrong(rendered):
    p = dataclasses.replace(rendered[0], depth0=np.zeros_like(rendered[0].depth0))
    k0, k1, _ = _supervision_oracle(rendered[0])(None, None)
    err = match_errors(p, k0, k1)
    assert np.isinf(err).all() and evaluate_pair(lambda a, b: (k0, k1, np.ones(len(k0))), p)["precision"] == 0.0


def _exact_scene_pair(rng, size=128):
    """A pair with exact geometry: a wavy depth surface seen by two cameras 10-30 degrees apart."""
    K = np.array([[110.0, 0, 63.5], [0, 110.0, 63.5], [0, 0, 1]])
    v, u = np.mgrid[:size, :size]
    depth0 = 2.0 + 0.4 * np.sin(u / 9.0) * np.cos(v / 13.0)
    axis = rng.normal(size=3)
    R = Rotation.from_rotvec(np.radians(rng.uniform(10, 30)) * axis / np.linalg.norm(axis)).as_matrix()
    T1 = np.eye(4)
    T1[:3, :3] = R
    centre = np.array([0, 0, 2.0])
    T1[:3, 3] = centre - R @ centre + rng.uniform(-0.1, 0.1, 3)  # orbit around the surface, plus a shift
    return Pair(image0=np.zeros((size, size), np.float32), image1=np.zeros((size, size), np.float32),
                depth0=depth0, K0=K, K1=K, T_cam0_obj=np.eye(4), T_cam1_obj=T1)  # no depth1: no occlusion test


def _exact_matches(pair, rng, n=400):
    """kpts0 at random integer pixels, kpts1 = their exact projections (written here, not the protocol's), kept
    where they land inside image 1, as a matcher's output does."""
    s = pair.depth0.shape[0]
    k0 = rng.integers(0, s, (n, 2)).astype(np.float64)
    K0, K1 = pair.K0.astype(np.float64), pair.K1.astype(np.float64)
    X = np.c_[k0, np.ones(n)] @ np.linalg.inv(K0).T * pair.depth0[k0[:, 1].astype(int), k0[:, 0].astype(int)][:, None]
    T = pair.T_cam1_obj.astype(np.float64)
    x = (X @ T[:3, :3].T + T[:3, 3]) @ K1.T
    k1 = x[:, :2] / x[:, 2:]
    inside = (k1 > 0).all(1) & (k1 < s - 1).all(1)
    return k0[inside], k1[inside]


def test_exact_matches_give_pose_auc_one_and_a_wrong_gt_does_not():
    rng = np.random.default_rng(1)
    recs, recs_swapped = [], []
    for _ in range(4):
        p = _exact_scene_pair(rng)
        k0, k1 = _exact_matches(p, rng)
        matcher = lambda a, b, k0=k0, k1=k1: (k0, k1, np.ones(len(k0)))  # noqa: E731
        recs.append(evaluate_pair(matcher, p))
        swapped = dataclasses.replace(p, T_cam0_obj=p.T_cam1_obj, T_cam1_obj=p.T_cam0_obj)
        recs_swapped.append(evaluate_pair(matcher, swapped))
    s = summarize(recs)
    assert s["precision"] == 1.0 and s["n_pose_pairs"] == 4
    for key in ("auc@5", "auc@10", "auc@20"):
        assert s[key] == pytest.approx(1.0, abs=1e-3)
    assert summarize(recs_swapped)["auc@5"] < 0.5


def test_error_auc_by_hand_and_pose_error_sign_fold():
    # curve through (0, 0), (1, 1/3), (3, 2/3), flat to the threshold; inf is never recalled
    aucs = error_auc([3.0, np.inf, 1.0], thresholds=(5.0, 2.0))
    assert aucs["auc@5"] == pytest.approx((1 / 6 + 1 + 4 / 3) / 5)
    assert aucs["auc@2"] == pytest.approx((1 / 6 + 1 / 3) / 2)
    T = np.eye(4)
    T[:3, 3] = [0.3, 0.0, 0.1]
    t_err, R_err = relative_pose_error(T, np.eye(3), -T[:3, 3])  # E fixes t up to sign
    assert t_err == pytest.approx(0.0, abs=1e-6) and R_err == pytest.approx(0.0, abs=1e-6)


def test_sift_is_precise_on_real_photo_homographies():
    pairs = homography_eval_pairs(3, seed=0, size=256)
    s = summarize([evaluate_pair(sift_matcher(), p) for p in pairs])
    assert s["precision"] > 0.8 and s["matches_per_pair"] > 30 and s["n_pose_pairs"] == 0


def test_stereo_pair_convention_and_sift_on_it():
    (p,) = stereo_pairs()
    h, w = p.image0.shape
    v, u = np.mgrid[8 : h - 8 : 4, 8 : w - 8 : 4]
    k0 = np.stack([u.ravel(), v.ravel()], 1).astype(np.float64)
    k1, valid = true_positions(p, k0)
    assert valid.mean() > 0.8
    np.testing.assert_allclose(k1[valid, 1], k0[valid, 1], atol=1e-6)  # rectified: same row

    def photometric(pts):
        img1 = cv2.remap(p.image1, pts[:, :1].astype(np.float32), pts[:, 1:].astype(np.float32),
                         cv2.INTER_LINEAR)[:, 0]
        return np.abs(img1 - p.image0[k0[valid, 1].astype(int), k0[valid, 0].astype(int)]).mean()

    mirrored = k1[valid].copy()
    mirrored[:, 0] = 2 * k0[valid, 0] - k1[valid, 0]  # the other reading of the disparity's sign
    assert photometric(k1[valid]) < 0.5 * photometric(mirrored)
    rec = evaluate_pair(sift_matcher(), p)
    assert rec["precision"] > 0.6 and rec["pose_err_deg"] < 5.0


def test_report_is_strict_json(tmp_path, rendered):
    def none(a, b):
        return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0)

    out = tmp_path / "mq.json"
    rep = evaluate_matchers({"sift": sift_matcher(), "none": none}, {"rendered": rendered[:2]}, out)
    text = json.loads(out.read_text(), parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))
    assert set(text["results"]) == {"sift", "none"} and text["protocol"]["precision_px"] == 3.0
    assert text["results"]["none"]["rendered"]["matches_per_pair"] == 0.0
    assert text["per_pair"]["none"]["rendered"][0]["pose_err_deg"] is None  # inf (no matches) -> null
    assert rep["results"]["none"]["rendered"]["auc@20"] == 0.0
