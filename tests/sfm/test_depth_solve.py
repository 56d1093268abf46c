"""The depth-only solve: the optimum of an independent solver, exact data gives the true depth, padding changes
nothing, each track's status is data, and the refined points are differentiable (checked by finite
differences)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from onepose_jax.data.scenes import look_at
from onepose_jax.ops.geometry import project, project_points, transform_points
from onepose_jax.sfm.depth_solve import (
    DepthSolveConfig,
    Tracks,
    point_on_ray,
    residuals,
    solve_depths,
    solve_depths_jax,
)


def _tracks(n=40, views=5, noise=0.5, seed=0, ragged=True):
    rng = np.random.default_rng(seed)
    K = np.array([[500.0, 0, 256], [0, 500.0, 256], [0, 0, 1]])
    cams = np.stack([look_at(np.array([np.cos(a), np.sin(a), 0.4]) * 0.8, np.zeros(3)) for a in np.linspace(0, 1.0, views + 1)])
    X = rng.uniform(-0.1, 0.1, (n, 3))
    uv = np.stack([project_points(K, T, X) for T in cams], 1)
    # the targets as the residual projects (with the reference's 1e-4 guard), so exact data has its optimum at
    # the true depth; the reference pixel is the exact projection (it only defines the ray)
    guarded = np.stack([project(K, transform_points(T, X), z_eps=1e-4)[0] for T in cams], 1)
    uv[:, 1:] = guarded[:, 1:]
    z = transform_points(cams[0], X)[:, 2]
    valid = np.ones((n, views), bool)
    if ragged:  # tracks of 2 to views+1 observations
        for i in range(n):
            valid[i, rng.integers(1, views + 1):] = False
    tr = Tracks(uv[:, 0], np.broadcast_to(K, (n, 3, 3)).copy(), np.broadcast_to(cams[0], (n, 4, 4)).copy(),
                uv[:, 1:] + rng.normal(0, noise, (n, views, 2)), np.broadcast_to(K, (n, views, 3, 3)).copy(),
                np.broadcast_to(cams[1:], (n, views, 4, 4)).copy(), valid, z * rng.uniform(0.95, 1.05, n))
    return tr, z


def test_exact_matches_give_the_true_depth():
    tr, z = _tracks(noise=0.0)
    sol = solve_depths(tr)
    assert sol.depth.dtype == np.float64
    np.testing.assert_allclose(sol.depth, z, rtol=1e-9)  # noise-free data: the optimum is the true depth
    assert (sol.cost <= 1e-12).all() and (sol.cost0 > sol.cost).all()


@pytest.mark.parametrize("solver", ["lm", "gauss-newton"])
def test_reaches_the_optimum_of_scipy_least_squares(solver):
    from scipy.optimize import least_squares

    tr, _ = _tracks(n=12, noise=0.7, seed=1)
    sol = solve_depths(tr, DepthSolveConfig(solver=solver, max_steps=50))
    assert (sol.status == 0).all(), sol.status
    with jax.enable_x64(True):
        res = jax.jit(residuals)
        for i in range(len(sol.depth)):
            track = tuple(jnp.asarray(np.asarray(f[i])) for f in (tr.ref_xy, tr.K_ref, tr.T_ref, tr.target_xy, tr.K,
                                                                  tr.T_cam_obj, tr.valid))
            fun = lambda d, track=track: np.asarray(res(jnp.float64(d[0]), track)).ravel()  # noqa: E731
            ref = least_squares(fun, [float(tr.depth0[i])], method="lm", xtol=1e-14, ftol=1e-14, gtol=1e-14)
            # a scalar, smooth problem: both solvers at the same stationary point to float64 round-off scale
            assert abs(sol.depth[i] - ref.x[0]) < 1e-9 * ref.x[0], (i, sol.depth[i], ref.x[0])


def test_padding_and_buckets_change_nothing():
    tr, _ = _tracks(n=37, noise=0.5, seed=2)
    a = solve_depths(tr, DepthSolveConfig(max_steps=30))
    b = solve_depths(tr, DepthSolveConfig(max_steps=30, track_bucket=7, obs_buckets=(5, 11)))
    np.testing.assert_allclose(a.depth, b.depth, rtol=1e-12)
    np.testing.assert_array_equal(a.status, b.status)
    # one track's data only moves that track
    moved = tr._replace(target_xy=tr.target_xy.copy())
    moved.target_xy[3] += 5.0
    c = solve_depths(moved, DepthSolveConfig(max_steps=30))
    others = np.arange(37) != 3
    np.testing.assert_allclose(c.depth[others], a.depth[others], rtol=1e-12)
    assert abs(c.depth[3] - a.depth[3]) > 1e-4


def test_a_non_converging_track_is_reported_not_raised():
    tr, _ = _tracks(n=8, noise=0.5, seed=3)
    sol = solve_depths(tr, DepthSolveConfig(max_steps=1))
    assert sol.status.shape == (8,) and (sol.status != 0).any()  # one step is not enough: flagged per track
    assert np.isfinite(sol.depth).all()


def test_refined_points_are_differentiable_in_the_matched_pixels():
    """d(point)/d(target pixels) by optimistix's implicit adjoint against central finite differences.

    Gauss-Newton converges to the optimum to round-off here, so its finite differences are exact to ~1e-10 of the
    largest entry (measured 5e-11 to 6e-9 for steps 1e-3 to 1e-5 px); the check at 1e-6 catches any error of the
    adjoint (a wrong sign or a dropped term is O(1)). Levenberg-Marquardt stops a little short of the optimum
    (its finite differences then carry that noise, measured 2e-4): its implicit Jacobian is checked against
    Gauss-Newton's at 1e-3."""
    tr, _ = _tracks(n=3, views=3, noise=0.5, seed=4, ragged=False)
    with jax.enable_x64(True):
        base = Tracks(*(jnp.asarray(np.asarray(f)) for f in tr))

        def make(solver):
            config = DepthSolveConfig(solver=solver, max_steps=60, rtol=1e-13, atol=1e-13)

            @jax.jit
            def points(target):
                depth, _ = solve_depths_jax(base._replace(target_xy=target), config)
                return point_on_ray(base.ref_xy, base.K_ref, base.T_ref, depth)

            return points

        gn, lm = make("gauss-newton"), make("lm")
        jac = np.asarray(jax.jacobian(gn)(base.target_xy))  # [T, 3, T, J, 2]
        eps = 1e-4
        fd = np.zeros_like(jac)
        t0 = np.asarray(base.target_xy)
        for idx in np.ndindex(t0.shape):
            up, down = t0.copy(), t0.copy()
            up[idx] += eps
            down[idx] -= eps
            fd[(..., *idx)] = (np.asarray(gn(jnp.asarray(up))) - np.asarray(gn(jnp.asarray(down)))) / (2 * eps)
        jac_lm = np.asarray(jax.jacobian(lm)(base.target_xy))
    scale = np.abs(jac).max()
    assert scale > 1e-5  # the points do depend on the matches
    np.testing.assert_allclose(jac, fd, rtol=0, atol=1e-6 * scale)
    np.testing.assert_allclose(jac_lm, jac, rtol=0, atol=1e-3 * scale)
    # a point depends only on its own track's pixels
    for t in range(3):
        off = [u for u in range(3) if u != t]
        assert np.abs(jac[t][:, off]).max() == 0.0
