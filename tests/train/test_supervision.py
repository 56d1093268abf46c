"""LoFTR-style GT from depth on exact synthetic geometry: a textured plane seen by two pinhole cameras."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from onepose_jax.ops.geometry import warp_with_depth
from onepose_jax.train.supervision import (
    DEFAULT,
    LOFTR_REFERENCE,
    SFM_LOFTR,
    coarse_grid,
    coarse_supervision,
    fine_supervision,
)
from scipy.spatial.transform import Rotation

H, W = 64, 80  # coarse grid 8 x 10
K = np.array([[60.0, 0.0, 40.0], [0.0, 60.0, 32.0], [0.0, 0.0, 1.0]])
EXACT = dataclasses.replace(DEFAULT, z_eps=0.0)  # exact projection, so grid-aligned warps stay on the grid


def _T(R=None, t=(0.0, 0.0, 0.0)):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = np.eye(3) if R is None else R, t
    return T


def plane_depth(K, T_cam_obj, hw, half_size=np.inf):
    """Analytic depth map of the object plane z_obj = 0 (|x|, |y| < half_size), 0 where it is not seen."""
    R, t = T_cam_obj[:3, :3], T_cam_obj[:3, 3]
    n_c = R[:, 2]  # plane normal in the camera frame
    v, u = np.mgrid[: hw[0], : hw[1]].astype(np.float64)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T  # z = 1
    with np.errstate(divide="ignore", invalid="ignore"):
        z = (n_c @ t) / (rays @ n_c)
    X_obj = (rays * z[..., None] - t) @ R  # R^T (Y - t)
    seen = (z > 0) & (np.abs(X_obj[..., 0]) < half_size) & (np.abs(X_obj[..., 1]) < half_size)
    return np.where(seen, z, 0.0)


def _np_spvs_coarse(depth0, depth1, K0, K1, T_cam0_obj, T_cam1_obj, stride=8):
    """LoFTR's `warp_kpts` + `spvs_coarse` (its warp mask discarded, cell 0 ignored) on numpy, for one pair."""

    def warp(kpts, d_src, d_dst, T, Ks, Kd):
        kl = np.round(kpts).astype(np.int64)
        d = d_src[kl[:, 1], kl[:, 0]]
        cam = (np.linalg.inv(Ks) @ (np.concatenate([kpts, np.ones((len(kpts), 1))], 1) * d[:, None]).T).T
        cam = cam @ T[:3, :3].T + T[:3, 3]
        p = cam @ Kd.T
        return p[:, :2] / (p[:, 2:] + 1e-4)

    T_10 = T_cam1_obj @ np.linalg.inv(T_cam0_obj)
    h0, w0, h1, w1 = (
        depth0.shape[0] // stride,
        depth0.shape[1] // stride,
        depth1.shape[0] // stride,
        depth1.shape[1] // stride,
    )
    g0 = np.stack(np.meshgrid(np.arange(w0), np.arange(h0)), -1).reshape(-1, 2) * stride
    g1 = np.stack(np.meshgrid(np.arange(w1), np.arange(h1)), -1).reshape(-1, 2) * stride
    wp0 = warp(g0.astype(float), depth0, depth1, T_10, K0, K1) / stride
    wp1 = warp(g1.astype(float), depth1, depth0, np.linalg.inv(T_10), K1, K0) / stride
    r0, r1 = np.round(wp0).astype(np.int64), np.round(wp1).astype(np.int64)
    n1 = r0[:, 0] + r0[:, 1] * w1
    n0 = r1[:, 0] + r1[:, 1] * w0
    n1[(r0[:, 0] < 0) | (r0[:, 0] >= w1) | (r0[:, 1] < 0) | (r0[:, 1] >= h1)] = 0
    n0[(r1[:, 0] < 0) | (r1[:, 0] >= w0) | (r1[:, 1] < 0) | (r1[:, 1] >= h0)] = 0
    correct = n0[n1] == np.arange(h0 * w0)
    correct[0] = False
    gt = np.zeros((h0 * w0, h1 * w1), bool)
    gt[np.where(correct)[0], n1[correct]] = True
    return gt


def _run(depth0, depth1, T0, T1, config=DEFAULT, K0=K, K1=K):
    f = jax.jit(lambda *a: coarse_supervision(*a, config=config))
    args = [jnp.asarray(a, jnp.float32) for a in (depth0, depth1, K0, K1, T0, T1)]
    return f(*args)


def _fronto_pair(shift_px, z=2.0, f=60.0):
    """Camera 1 = camera 0 moved along +x so the plane at depth z moves by -shift_px pixels (f tx / z)."""
    T0 = _T(t=(0.0, 0.0, z))
    T1 = _T(t=(-shift_px * z / f, 0.0, z))
    return T0, T1, plane_depth(K, T0, (H, W)), plane_depth(K, T1, (H, W))


def test_coarse_grid_is_cell_corners_row_major():
    g = np.asarray(coarse_grid((24, 32), 8))
    assert g.shape == (12, 2)
    np.testing.assert_array_equal(g[:5], [[0, 0], [8, 0], [16, 0], [24, 0], [0, 8]])


def test_identity_pose_gives_identity_assignment():
    T0, _, d0, _ = _fronto_pair(0.0)
    sup = _run(d0, d0, T0, T0, EXACT)
    ij = np.stack(np.meshgrid(np.arange(W // 8), np.arange(H // 8)), -1).reshape(-1, 2)
    # Strict covisibility 0 < x < W - 1 (LoFTR) drops the points on the top row and left column.
    inner = (ij[:, 0] > 0) & (ij[:, 1] > 0)
    np.testing.assert_array_equal(np.asarray(sup.conf_matrix_gt), np.diag(inner))
    np.testing.assert_array_equal(np.asarray(sup.matched0), inner)
    np.testing.assert_allclose(np.asarray(sup.w_kpts0), np.asarray(coarse_grid((H, W), 8)), atol=1e-4)
    # The reference discards the warp mask: every cell but 0 matches itself.
    ref = _run(d0, d0, T0, T0, LOFTR_REFERENCE)
    np.testing.assert_array_equal(np.asarray(ref.conf_matrix_gt), np.diag(np.arange(len(ij)) > 0))


def test_translation_recovers_known_cells_and_zero_fine_gt():
    T0, T1, d0, d1 = _fronto_pair(16.0)  # exactly two cells to the left
    sup = _run(d0, d1, T0, T1, EXACT)
    expected = np.zeros((80, 80), bool)
    for r in range(1, 8):  # 0 < 8 r < H - 1
        for c in range(3, 10):  # 0 < 8 c - 16 < W - 1, and its loop-back 8 (c - 2) + 16 < W - 1
            if 8 * (c - 2) + 16 < W - 1:
                expected[r * 10 + c, r * 10 + c - 2] = True
    np.testing.assert_array_equal(np.asarray(sup.conf_matrix_gt), expected)
    i_ids, j_ids = np.nonzero(expected)
    np.testing.assert_array_equal(np.asarray(sup.j_ids_gt)[i_ids], j_ids)
    expec, valid = fine_supervision(sup, jnp.asarray(i_ids), jnp.asarray(j_ids), (H, W), config=EXACT)
    assert np.all(np.asarray(valid))
    np.testing.assert_allclose(np.asarray(expec), 0.0, atol=1e-5)


@pytest.mark.parametrize(
    "config, expected_x", [(EXACT, -3 / 2 / 2), (dataclasses.replace(SFM_LOFTR, z_eps=0.0), -3 / 2 / 4)]
)
def test_fine_gt_subcell_offset(config, expected_x):
    T0, T1, d0, d1 = _fronto_pair(3.0)  # 3 px left: nearest cell unchanged, offset -3 px
    sup = _run(d0, d1, T0, T1, config)
    i_ids = np.nonzero(np.asarray(sup.matched0))[0]
    assert len(i_ids) > 30
    j_ids = np.asarray(sup.j_ids_gt)[i_ids]
    np.testing.assert_array_equal(j_ids, i_ids)
    expec, _ = fine_supervision(sup, jnp.asarray(i_ids), jnp.asarray(j_ids), (H, W), config=config)
    np.testing.assert_allclose(np.asarray(expec), np.tile([expected_x, 0.0], (len(i_ids), 1)), atol=1e-5)


def _tilted_pair():
    T0 = _T(Rotation.from_rotvec([0.05, -0.1, 0.02]).as_matrix(), (0.05, 0.02, 2.0))
    T1 = _T(Rotation.from_rotvec([0.12, 0.18, -0.06]).as_matrix(), (-0.2, 0.1, 2.3))
    return T0, T1, plane_depth(K, T0, (H, W), 0.9), plane_depth(K, T1, (H, W), 0.9)


def test_general_pose_matches_analytic_projection():
    T0, T1, d0, d1 = _tilted_pair()
    sup = _run(d0, d1, T0, T1)
    i_ids = np.nonzero(np.asarray(sup.matched0))[0]
    j_ids = np.asarray(sup.j_ids_gt)[i_ids]
    assert len(i_ids) > 20
    # Analytic: back-project grid i with the plane's exact depth, project into camera 1 (float64).
    g0 = np.asarray(coarse_grid((H, W), 8), np.float64)[i_ids]
    z0 = d0[g0[:, 1].astype(int), g0[:, 0].astype(int)]
    X0 = (np.concatenate([g0, np.ones((len(g0), 1))], 1) @ np.linalg.inv(K).T) * z0[:, None]
    X1 = (X0 - T0[:3, 3]) @ T0[:3, :3] @ T1[:3, :3].T + T1[:3, 3]
    uv1 = X1[:, :2] / X1[:, 2:] @ np.diag([K[0, 0], K[1, 1]]) + K[:2, 2]
    np.testing.assert_allclose(np.asarray(sup.w_kpts0)[i_ids], uv1, atol=0.02)  # z_eps = 1e-4 at z ~ 2 m
    cells = np.round(uv1 / 8).astype(int)
    np.testing.assert_array_equal(cells[:, 0] + cells[:, 1] * (W // 8), j_ids)
    # one match per row and per column
    gt = np.asarray(sup.conf_matrix_gt)
    assert gt.sum() == len(i_ids) and gt.sum(0).max() == 1 and gt.sum(1).max() == 1


def test_reference_mode_equals_numpy_loftr():
    with jax.enable_x64(True):
        for T0, T1, d0, d1 in (_tilted_pair(), _fronto_pair(11.0)):
            f = jax.jit(lambda *a: coarse_supervision(*a, config=LOFTR_REFERENCE))
            sup = f(*(jnp.asarray(a) for a in (d0, d1, K, K, T0, T1)))
            np.testing.assert_array_equal(
                np.asarray(sup.conf_matrix_gt), _np_spvs_coarse(d0, d1, K, K, T0, T1)
            )


def test_occluder_in_view1_is_rejected():
    T0, T1, d0, d1 = _fronto_pair(16.0)
    clean = _run(d0, d1, T0, T1, EXACT)
    d1_occ = d1.copy()
    d1_occ[20:45, 30:55] = 0.7  # something in front of the plane, seen only by camera 1
    occ = _run(d0, d1_occ, T0, T1, EXACT)
    w = np.asarray(clean.w_kpts0)
    hidden = (w[:, 0] >= 30) & (w[:, 0] < 55) & (w[:, 1] >= 20) & (w[:, 1] < 45)  # floor lookup in the box
    assert hidden.sum() >= 6
    assert not np.any(np.asarray(occ.valid0)[hidden]) and np.all(np.asarray(clean.valid0)[hidden])
    assert not np.any(np.asarray(occ.matched0)[hidden]) and np.all(np.asarray(clean.matched0)[hidden])
    np.testing.assert_array_equal(np.asarray(occ.matched0)[~hidden], np.asarray(clean.matched0)[~hidden])
    # without the depth-consistency check the occluded points pass the warp test
    no_check = _run(d0, d1_occ, T0, T1, dataclasses.replace(EXACT, depth_consistency_thr=None))
    assert np.all(np.asarray(no_check.valid0)[hidden])


def test_missing_depth_and_out_of_image_are_rejected():
    T0, T1, d0, d1 = _fronto_pair(16.0)
    d0_hole = d0.copy()
    d0_hole[:, 40:] = 0.0  # no depth on the right half of view 0
    sup = _run(d0_hole, d1, T0, T1, EXACT)
    g = np.asarray(coarse_grid((H, W), 8))
    assert not np.any(np.asarray(sup.valid0)[g[:, 0] >= 40])
    assert not np.any(np.asarray(sup.matched0)[g[:, 0] >= 40]) and np.any(np.asarray(sup.matched0))
    # columns 0..2 of view 0 warp to x <= 0
    assert not np.any(np.asarray(sup.valid0)[g[:, 0] <= 16])


def test_warp_matches_numpy_formula():
    T0, T1, d0, d1 = _tilted_pair()
    rng = np.random.default_rng(0)
    kpts = rng.uniform([0, 0], [W - 1, H - 1], (50, 2))
    T_10 = T1 @ np.linalg.inv(T0)
    loftr = dict(z_eps=1e-4, lookup="floor")  # LoFTR's warp_kpts settings, as coarse_supervision passes them
    with jax.enable_x64(True):
        w, valid = warp_with_depth(*(jnp.asarray(a) for a in (kpts, d0, K, K, T_10, d1)), **loftr)
    # the numpy path of the same function gives the same warp and mask
    w_np, valid_np = warp_with_depth(kpts, d0, K, K, T_10, d1, **loftr)
    assert isinstance(w_np, np.ndarray) and w_np.dtype == np.float64
    np.testing.assert_allclose(w_np, np.asarray(w), rtol=1e-12)
    np.testing.assert_array_equal(valid_np, np.asarray(valid))
    kl = np.round(kpts).astype(int)
    z0 = d0[kl[:, 1], kl[:, 0]]
    X1 = (np.concatenate([kpts, np.ones((50, 1))], 1) * z0[:, None]) @ np.linalg.inv(K).T @ T_10[
        :3, :3
    ].T + T_10[:3, 3]
    p = X1 @ K.T
    uv = p[:, :2] / (p[:, 2:] + 1e-4)
    np.testing.assert_allclose(np.asarray(w), uv, rtol=1e-12)
    inside = (uv[:, 0] > 0) & (uv[:, 0] < W - 1) & (uv[:, 1] > 0) & (uv[:, 1] < H - 1)
    ul = np.where(inside[:, None], uv, 0).astype(int)
    d1w = d1[ul[:, 1], ul[:, 0]]
    with np.errstate(divide="ignore", invalid="ignore"):
        consistent = np.abs((d1w - X1[:, 2]) / d1w) < 0.2
    np.testing.assert_array_equal(np.asarray(valid), (z0 != 0) & inside & consistent)
    assert 0 < np.asarray(valid).sum() < 50


def test_vmap_over_batch_equals_single():
    pairs = [_fronto_pair(16.0), _tilted_pair()]
    stack = [np.stack([p[k] for p in pairs]).astype(np.float32) for k in (2, 3, 0, 1)]
    Ks = np.stack([K, K]).astype(np.float32)
    batched = jax.jit(jax.vmap(lambda d0, d1, K0, K1, T0, T1: coarse_supervision(d0, d1, K0, K1, T0, T1)))(
        stack[0], stack[1], Ks, Ks, stack[2], stack[3]
    )
    for b, (T0, T1, d0, d1) in enumerate(pairs):
        single = _run(d0, d1, T0, T1)
        for name in ("conf_matrix_gt", "matched0", "valid0", "valid1"):
            np.testing.assert_array_equal(
                np.asarray(getattr(batched, name))[b], np.asarray(getattr(single, name))
            )


def test_bad_inputs_raise(unchecked):
    d = np.ones((H, W), np.float32)
    with pytest.raises(ValueError, match="K0 must be 3x3"):
        coarse_supervision(d, d, np.eye(4), K, np.eye(4), np.eye(4))
    with pytest.raises(ValueError, match="T_cam1_obj must be a 4x4"):
        coarse_supervision(d, d, K, K, np.eye(4), np.eye(3))
    with pytest.raises(ValueError, match="smaller than one coarse cell"):
        coarse_supervision(np.ones((4, 4)), d, K, K, np.eye(4), np.eye(4))
    with pytest.raises(ValueError, match="depth must be a depth map"):
        warp_with_depth(np.ones((3, 2)), np.ones((1, 4, 4)), K, K, np.eye(4), d)
