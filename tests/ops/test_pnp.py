"""Pose from 2D-3D matches (ops.pnp): the reference's EPnP-RANSAC recovers a pose through outliers and records
failures; the refinement reaches the least-squares optimum of scipy on the same residuals, and its gradients
in the keypoints and points are those of finite differences (implicit differentiation)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from onepose_jax.ops.geometry import pose_errors
from onepose_jax.ops.pnp import PnPConfig, RefineConfig, pose_residuals, ransac_pnp, refine_pose

K = np.array([[500.0, 0, 255.5], [0, 500.0, 255.5], [0, 0, 1]])


def _scene(seed=0, n=200, noise=0.5, outliers=0.3):
    rng = np.random.default_rng(seed)
    X = rng.uniform(-0.08, 0.08, (n, 3))
    a = rng.normal(size=3)
    a = a / np.linalg.norm(a) * 0.6
    from onepose_jax.ops.geometry import axis_angle_to_matrix

    T = np.eye(4)
    T[:3, :3] = np.asarray(axis_angle_to_matrix(jnp.asarray(a)))
    T[:3, 3] = [0.02, -0.01, 0.55]
    cam = X @ T[:3, :3].T + T[:3, 3]
    x = (cam @ K.T)[:, :2] / (cam @ K.T)[:, 2:]
    x = x + rng.normal(scale=noise, size=x.shape)
    bad = rng.random(n) < outliers
    x[bad] = rng.uniform(0, 511, (bad.sum(), 2))
    return X, x, T, bad


def test_ransac_recovers_the_pose_through_outliers():
    X, x, T, bad = _scene()
    r = ransac_pnp(X, x, K, PnPConfig(threshold_px=3.3))
    assert r.ok and r.inliers.dtype == bool
    R_err, t_err = pose_errors(r.T_cam_obj, T)
    assert R_err < 0.5 and t_err < 0.005, (R_err, t_err)  # degrees, metres
    # the inliers are the good matches (a 30 % outlier set, 0.5 px noise, 3.3 px threshold)
    assert (r.inliers & bad).sum() <= 2 and r.inliers[~bad].mean() > 0.95
    again = ransac_pnp(X, x, K, PnPConfig(threshold_px=3.3))  # seeded: the same answer
    np.testing.assert_array_equal(again.T_cam_obj, r.T_cam_obj)


@pytest.mark.parametrize("method", ["reference", "colmap", "magsac"])
def test_each_solver_recovers_an_exact_pose_through_outliers(method):
    """Exact matches mixed with 30 % outliers: every solver returns the true pose (to float round-off), with the
    exact matches as its inliers, also where the points lie on one plane (one face of an object); a second run
    gives the same answer (seeded)."""
    X, x, T, bad = _scene(seed=3, noise=0.0)
    cfg = PnPConfig(threshold_px=2.0, method=method)
    r = ransac_pnp(X, x, K, cfg)
    assert r.ok, r.status
    R_err, t_err = pose_errors(r.T_cam_obj, T)
    assert R_err < 1e-3 and t_err < 1e-5, (method, R_err, t_err)
    assert (r.inliers & bad).sum() <= 1 and r.inliers[~bad].all()
    np.testing.assert_array_equal(ransac_pnp(X, x, K, cfg).T_cam_obj, r.T_cam_obj)
    flat = X.copy()
    flat[:, 2] = 0.0
    cam = flat @ T[:3, :3].T + T[:3, 3]
    xf = (cam @ K.T)[:, :2] / (cam @ K.T)[:, 2:]
    xf[bad] = x[bad]
    r = ransac_pnp(flat, xf, K, cfg)
    assert r.ok and pose_errors(r.T_cam_obj, T)[0] < 1e-3, (method, r.status)


@pytest.mark.parametrize("method", ["colmap", "magsac"])
def test_each_solver_records_failures(method, unchecked):
    cfg = PnPConfig(threshold_px=0.01, method=method)
    rng = np.random.default_rng(1)  # pure noise: no pose explains enough of it
    r = ransac_pnp(rng.uniform(-0.1, 0.1, (40, 3)), rng.uniform(0, 511, (40, 2)), K, cfg)
    assert r.T_cam_obj is None or r.inliers.sum() < 10
    X, x, _, _ = _scene(n=5)
    assert ransac_pnp(X, x, K, cfg).status == "too-few-matches"
    with pytest.raises(ValueError, match="method must be one of"):
        PnPConfig(method="p3p")


def test_failures_are_recorded_not_identity(unchecked):
    X, x, _, _ = _scene(n=5)
    r = ransac_pnp(X, x, K)
    assert not r.ok and r.status == "too-few-matches" and r.T_cam_obj is None and not r.inliers.any()
    assert np.array_equal(ransac_pnp(X, x, K, PnPConfig(identity_on_failure=True)).T_cam_obj, np.eye(4))
    rng = np.random.default_rng(1)  # pure noise: no pose explains enough of it
    r = ransac_pnp(rng.uniform(-0.1, 0.1, (40, 3)), rng.uniform(0, 511, (40, 2)), K, PnPConfig(threshold_px=0.01))
    assert not r.ok and (r.status == "no-solution" or r.status.startswith("opencv-error")) and r.T_cam_obj is None
    with pytest.raises(ValueError, match="40 object points but 39 pixels"):
        ransac_pnp(np.zeros((40, 3)), np.zeros((39, 2)), K)


def test_nan_matches_are_dropped_and_degenerate_points_are_failures(unchecked):
    X, x, T, bad = _scene(outliers=0.0)
    Xn, xn = X.copy(), x.copy()
    Xn[::7, 1] = np.nan  # a NaN in a point or a pixel: that match is no match
    xn[3::7, 0] = np.inf
    r = ransac_pnp(Xn, xn, K)
    assert r.ok and not r.inliers[::7].any() and not r.inliers[3::7].any()
    assert pose_errors(r.T_cam_obj, T)[0] < 0.5
    nan = np.full_like(X, np.nan)
    assert ransac_pnp(nan, x, K).status == "too-few-matches"
    line = np.linspace(0, 1, len(X))[:, None] * np.array([[0.05, 0.02, 0.01]])  # all points on one line
    r = ransac_pnp(line, x, K)
    assert r.status == "degenerate-points" and r.T_cam_obj is None
    # coplanar points are a valid PnP problem (a planar target): the pose comes back
    flat = X.copy()
    flat[:, 2] = 0.0
    cam = flat @ T[:3, :3].T + T[:3, 3]
    r = ransac_pnp(flat, (cam @ K.T)[:, :2] / (cam @ K.T)[:, 2:], K)
    assert r.ok and pose_errors(r.T_cam_obj, T)[0] < 0.5
    with pytest.raises(ValueError, match="non-finite"):
        ransac_pnp(X, x, np.full((3, 3), np.nan))


def test_refinement_reaches_the_scipy_optimum():
    from scipy.optimize import least_squares

    jax.config.update("jax_enable_x64", True)
    try:
        X, x, T, bad = _scene(seed=2, noise=1.0, outliers=0.0)
        T0 = T.copy()
        T0[:3, 3] += [0.003, -0.002, 0.01]  # a rough start
        T_ref, code = refine_pose(jnp.asarray(T0), jnp.asarray(X), jnp.asarray(x), jnp.asarray(K))
        assert int(code) == 0
        w = np.ones(len(X))

        def res(d):
            return np.asarray(pose_residuals(jnp.asarray(d), jnp.asarray(T0), jnp.asarray(X), jnp.asarray(x),
                                             jnp.asarray(K), jnp.asarray(w))).reshape(-1)

        d = least_squares(res, np.zeros(6), xtol=1e-14, ftol=1e-14, gtol=1e-14).x
        from onepose_jax.ops.geometry import axis_angle_to_matrix

        R_sp = np.asarray(axis_angle_to_matrix(jnp.asarray(d[:3]))) @ T0[:3, :3]
        np.testing.assert_allclose(np.asarray(T_ref)[:3, :3], R_sp, atol=1e-9)
        np.testing.assert_allclose(np.asarray(T_ref)[:3, 3], T0[:3, 3] + d[3:], atol=1e-10)
        # the refined pose is closer to the truth than the start (1 px noise over 200 points)
        assert pose_errors(np.asarray(T_ref), T)[1] < 0.2 * pose_errors(T0, T)[1]
    finally:
        jax.config.update("jax_enable_x64", False)


def test_refined_pose_is_differentiable_in_keypoints_and_points():
    """d(refined pose)/d(keypoints, points) by optimistix's implicit adjoint against central differences of
    the whole solve, in float64."""
    jax.config.update("jax_enable_x64", True)
    try:
        X, x, T, _ = _scene(seed=3, n=12, noise=1.0, outliers=0.0)
        T0, X, x, Kj = jnp.asarray(T), jnp.asarray(X), jnp.asarray(x), jnp.asarray(K)
        cfg = RefineConfig(max_steps=100, rtol=1e-13, atol=1e-13)

        def f(x2, X3):
            Tr, _ = refine_pose(T0, X3, x2, Kj, config=cfg)
            return jnp.concatenate([Tr[:3, :3].reshape(-1), 10.0 * Tr[:3, 3]])

        # jitted: one program for the 12 solves of the differences and one for the Jacobian (eagerly, each call
        # would compile every operation around the solver again)
        jx, jX = (np.asarray(j) for j in jax.jit(jax.jacobian(f, argnums=(0, 1)))(x, X))
        f_jit = jax.jit(f)
        # steps: far above the solve's precision (about 1e-12) and far below the scale of each input (pixels,
        # metres of a 16 cm object), so central differences are good to about 1e-6 relative
        for arg, jac, eps in ((0, jx, 1e-3), (1, jX, 1e-5)):
            base = np.asarray((x, X)[arg])
            for idx in [(0, 0), (5, 1), (11, arg)]:
                e = np.zeros_like(base)
                e[idx] = eps
                args_p = [x, X]
                args_m = [x, X]
                args_p[arg] = jnp.asarray(base + e)
                args_m[arg] = jnp.asarray(base - e)
                fd = (np.asarray(f_jit(*args_p)) - np.asarray(f_jit(*args_m))) / (2 * eps)
                # to 1e-5 of the column's scale (the differences are good to about 1e-6): a dropped derivative
                # path or a wrong sign is off by the entry itself
                np.testing.assert_allclose(jac[(slice(None), *idx)], fd, rtol=1e-4, atol=1e-5 * float(np.abs(fd).max()))
        assert float(np.abs(jx).max()) > 1e-6  # not a vanishing gradient
    finally:
        jax.config.update("jax_enable_x64", False)
