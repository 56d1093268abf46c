"""SE(3), camera and rotation helpers against numpy / scipy and against their defining identities."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from onepose_jax.ops import geometry as g
from scipy.spatial.transform import Rotation


def _random_T(rng, n=None):
    R = Rotation.random(n, random_state=rng).as_matrix()
    t = rng.normal(size=(3,) if n is None else (n, 3))
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3], T[..., :3, 3], T[..., 3, 3] = R, t, 1.0
    return T


def _K():
    return np.array([[500.0, 0.0, 255.5], [0.0, 480.0, 250.0], [0.0, 0.0, 1.0]])


def test_invert_and_compose_match_numpy():
    rng = np.random.default_rng(0)
    T = _random_T(rng, 5)
    with jax.enable_x64(True):
        inv = np.asarray(g.invert(jnp.asarray(T)))
        np.testing.assert_allclose(inv, np.linalg.inv(T), atol=1e-12)
        np.testing.assert_allclose(
            np.asarray(g.compose(jnp.asarray(T), inv)), np.broadcast_to(np.eye(4), T.shape), atol=1e-12
        )
        assert g.invert(jnp.asarray(T)).dtype == jnp.float64
    inv32 = np.asarray(g.invert(jnp.asarray(T, jnp.float32)))
    np.testing.assert_allclose(inv32, np.linalg.inv(T), atol=1e-5)


def test_relative_pose_maps_camera0_points_to_camera1():
    rng = np.random.default_rng(1)
    T_cam0_obj, T_cam1_obj = _random_T(rng), _random_T(rng)
    X_obj = rng.normal(size=(7, 3))
    with jax.enable_x64(True):
        T_cam1_cam0 = g.relative_pose(jnp.asarray(T_cam1_obj), jnp.asarray(T_cam0_obj))
        X_cam0 = g.transform_points(jnp.asarray(T_cam0_obj), jnp.asarray(X_obj))
        X_cam1 = np.asarray(g.transform_points(T_cam1_cam0, X_cam0))
    expected = X_obj @ T_cam1_obj[:3, :3].T + T_cam1_obj[:3, 3]
    np.testing.assert_allclose(X_cam1, expected, atol=1e-12)


def test_camera_center_projects_to_origin():
    rng = np.random.default_rng(2)
    T = _random_T(rng)
    C = np.asarray(g.camera_center(jnp.asarray(T, jnp.float32)))
    np.testing.assert_allclose(T[:3, :3] @ C + T[:3, 3], 0.0, atol=1e-5)


@pytest.mark.parametrize("z_eps", [0.0, 1e-4, 1e-6])
def test_project_matches_formula_and_backproject_inverts(z_eps):
    rng = np.random.default_rng(3)
    K = _K()
    X = np.concatenate([rng.uniform(-1, 1, (11, 2)), rng.uniform(0.5, 3, (11, 1))], -1)
    with jax.enable_x64(True):
        uv, z = g.project(jnp.asarray(K), jnp.asarray(X), z_eps=z_eps)
        uvw = X @ K.T
        np.testing.assert_allclose(np.asarray(uv), uvw[:, :2] / (uvw[:, 2:] + z_eps), rtol=1e-13)
        np.testing.assert_array_equal(np.asarray(z), X[:, 2])
        back = g.backproject(
            jnp.asarray(K), g.project(jnp.asarray(K), jnp.asarray(X))[0], jnp.asarray(X[:, 2])
        )
    np.testing.assert_allclose(np.asarray(back), X, atol=1e-12)


def test_rotation_error_known_angles_and_clamps():
    rng = np.random.default_rng(4)
    R_gt = Rotation.random(random_state=rng).as_matrix()
    for deg in [0.0, 0.5, 3.0, 45.0, 179.0]:
        axis = rng.normal(size=3)
        dR = Rotation.from_rotvec(np.radians(deg) * axis / np.linalg.norm(axis)).as_matrix()
        with jax.enable_x64(True):
            err = float(g.rotation_error_deg(jnp.asarray(dR @ R_gt), jnp.asarray(R_gt)))
        # The trace-based angle resolves small angles only to about sqrt(rounding of the trace): 1 - cos t ~ t^2 / 2,
        # so a trace off by a few eps64 moves t by ~sqrt(8 eps64) rad = 2.4e-6 deg (measured 1.2e-6 deg at t = 0
        # without FMA). A real bug (a missing transpose, radians for degrees, a wrong trace) is off by far more.
        assert err == pytest.approx(deg, abs=float(np.degrees(np.sqrt(8 * np.finfo(np.float64).eps))))
    # trace slightly above 3 (reference clamp) and slightly below -1 (our extra clamp): no NaN.
    assert float(g.rotation_error_deg(jnp.eye(3) * (1 + 1e-6), jnp.eye(3))) == 0.0
    flip = np.diag([-1.0, -1.0, 1.0]) * (1 + 1e-6)
    assert float(g.rotation_error_deg(jnp.asarray(flip, jnp.float32), jnp.eye(3))) == pytest.approx(180.0)


def test_pose_errors_and_translation_error():
    rng = np.random.default_rng(5)
    T_gt = _random_T(rng)
    T_pred = T_gt.copy()
    T_pred[:3, 3] += [0.03, -0.04, 0.0]
    r, t = g.pose_errors(jnp.asarray(T_pred, jnp.float32), jnp.asarray(T_gt, jnp.float32))
    assert float(r) == pytest.approx(0.0, abs=0.05)  # float32 arccos near 1 resolves ~0.03 deg
    assert float(t) == pytest.approx(0.05, rel=1e-5)


ANGLES = [0.0, 1e-12, 1e-7, 1e-4, 1e-3, 2e-3, 0.3, 1.5, 2.09, 2.1, 3.0, np.pi - 1e-3, np.pi - 1e-6, np.pi]


@pytest.mark.parametrize("angle", ANGLES)
def test_axis_angle_roundtrip_matches_scipy_float64(angle):
    rng = np.random.default_rng(int(angle * 1e6) % 2**31)
    axis = rng.normal(size=3)
    w = angle * axis / np.linalg.norm(axis)
    with jax.enable_x64(True):
        R = g.axis_angle_to_matrix(jnp.asarray(w))
        np.testing.assert_allclose(np.asarray(R), Rotation.from_rotvec(w).as_matrix(), atol=1e-14)
        w_back = np.asarray(g.matrix_to_axis_angle(R))
    if angle > np.pi - 1e-9:  # at exactly pi, w and -w are the same rotation
        w_back = w_back if np.dot(w_back, w) >= 0 else -w_back
    np.testing.assert_allclose(w_back, w, atol=1e-12)


@pytest.mark.parametrize("angle", ANGLES)
def test_axis_angle_float32_precision(angle):
    axis = np.array([0.3, -0.5, 0.81])
    w = angle * axis / np.linalg.norm(axis)
    R = g.axis_angle_to_matrix(jnp.asarray(w, jnp.float32))
    np.testing.assert_allclose(np.asarray(R), Rotation.from_rotvec(w).as_matrix(), atol=3e-7)
    w_back = np.asarray(g.matrix_to_axis_angle(jnp.asarray(Rotation.from_rotvec(w).as_matrix(), jnp.float32)))
    if angle > np.pi - 1e-5:
        w_back = w_back if np.dot(w_back, w) >= 0 else -w_back
    np.testing.assert_allclose(w_back, w, atol=2e-6)


@jax.jit
def _all_rotation_grads(w):
    """Gradients through every rotation conversion at w (jitted once: hypothesis then runs fast)."""
    gw = jax.grad(lambda v: jnp.sum(g.axis_angle_to_matrix(v) * jnp.arange(9.0).reshape(3, 3)))(w)
    R = g.axis_angle_to_matrix(w)
    gR = jax.grad(lambda M: jnp.sum(g.matrix_to_axis_angle(M) * jnp.array([1.0, 2.0, 3.0])))(R)
    gq = jax.grad(lambda M: jnp.sum(g.matrix_to_quat_wxyz(M) * jnp.array([1.0, 2.0, 3.0, 4.0])))(R)
    gqm = jax.grad(lambda q: jnp.sum(g.quat_wxyz_to_matrix(q)))(g.matrix_to_quat_wxyz(R))
    return gw, gR, gq, gqm


@settings(max_examples=60, deadline=None)
@given(
    angle=st.sampled_from(ANGLES) | st.floats(0.0, np.pi),
    axis=st.tuples(*[st.floats(-1, 1)] * 3).filter(lambda a: np.linalg.norm(a) > 1e-3),
)
def test_rotation_gradients_finite(angle, axis):
    w = jnp.asarray(angle * np.asarray(axis) / np.linalg.norm(axis), jnp.float32)
    for grad in _all_rotation_grads(w):
        assert np.all(np.isfinite(np.asarray(grad)))


def test_log_exp_jacobian_is_identity_away_from_pi():
    """d log(exp(w)) / dw = I: checks the gradients are right, not only finite (including at w = 0)."""
    with jax.enable_x64(True):
        jac = jax.jit(jax.jacobian(lambda v: g.matrix_to_axis_angle(g.axis_angle_to_matrix(v))))
        for w in ([0.0, 0.0, 0.0], [1e-5, -2e-5, 0.0], [0.3, 0.2, -0.1], [2.0, 0.5, 1.0]):
            np.testing.assert_allclose(np.asarray(jac(jnp.asarray(w))), np.eye(3), atol=1e-9)


def test_quaternion_conversions_match_scipy():
    rng = np.random.default_rng(6)
    Rs = Rotation.random(50, random_state=rng)
    special = Rotation.from_rotvec([[np.pi, 0, 0], [0, np.pi, 0], [0, 0, np.pi], [0, 0, 0]])
    Rs = Rotation.concatenate([Rs, special])
    q_ref = Rs.as_quat(scalar_first=True)
    q_ref = np.where(q_ref[:, :1] < 0, -q_ref, q_ref)
    with jax.enable_x64(True):
        q = np.asarray(g.matrix_to_quat_wxyz(jnp.asarray(Rs.as_matrix())))
        np.testing.assert_allclose(q, q_ref, atol=1e-12)
        R = np.asarray(g.quat_wxyz_to_matrix(jnp.asarray(3.0 * q_ref)))  # un-normalised input
        np.testing.assert_allclose(R, Rs.as_matrix(), atol=1e-12)
    assert np.all(q[:, 0] >= 0)


def test_is_rigid_numpy_and_jax():
    rng = np.random.default_rng(7)
    T = _random_T(rng)
    bad = {
        "scaled": T * np.diag([1.01, 1.0, 1.0, 1.0]),
        "reflection": T @ np.diag([-1.0, 1.0, 1.0, 1.0]),
        "last_row": T + np.array([[0, 0, 0, 0]] * 3 + [[0.1, 0, 0, 0]]),
        "nan": np.where(np.eye(4) > 0, np.nan, T),
    }
    assert bool(g.is_rigid(T)) and isinstance(g.is_rigid(T), np.ndarray) and g.is_rigid(T).shape == ()
    assert bool(g.is_rigid(T.tolist()))
    for name, B in bad.items():
        assert not bool(g.is_rigid(B)), name
        assert not bool(jax.jit(g.is_rigid)(jnp.asarray(B))), name
    assert not bool(g.is_rigid(np.eye(3)))
    batch = np.stack([T, bad["scaled"], bad["reflection"]])
    np.testing.assert_array_equal(g.is_rigid(batch), [True, False, False])
    np.testing.assert_array_equal(
        np.asarray(jax.jit(g.is_rigid)(jnp.asarray(batch, jnp.float32))), [True, False, False]
    )
    # tolerance: an orthonormality error of 1e-6 passes at 1e-4, fails at 1e-8
    near = T.copy()
    near[0, 0] += 1e-6
    assert bool(g.is_rigid(near, 1e-4)) and not bool(g.is_rigid(near, 1e-8))


def test_assert_rigid_messages(unchecked):
    T = _random_T(np.random.default_rng(8))
    np.testing.assert_array_equal(g.assert_rigid(T), T)
    with pytest.raises(ValueError, match=r"poses/3.txt: expected a 4x4"):
        g.assert_rigid(np.eye(3), name="poses/3.txt")
    with pytest.raises(ValueError, match="determinant"):
        g.assert_rigid(T @ np.diag([-1.0, 1, 1, 1]))
    with pytest.raises(ValueError, match="orthonormal"):
        g.assert_rigid(T * np.diag([2.0, 1, 1, 1]))
    with pytest.raises(ValueError, match="last row"):
        g.assert_rigid(T + np.array([[0, 0, 0, 0]] * 3 + [[0, 0, 1.0, 0]]))
    with pytest.raises(ValueError, match="non-finite"):
        g.assert_rigid(np.full((4, 4), np.nan))


def test_bad_shapes_raise_clear_errors(unchecked):
    with pytest.raises(ValueError, match="4x4"):
        g.invert(jnp.eye(3))
    with pytest.raises(ValueError, match="points_a"):
        g.transform_points(jnp.eye(4), jnp.ones((5, 2)))
    with pytest.raises(ValueError, match="K must be 3x3"):
        g.project(jnp.eye(4), jnp.ones((5, 3)))
    with pytest.raises(ValueError, match="depth must have shape"):
        g.backproject(jnp.eye(3), jnp.ones((5, 2)), jnp.ones((4,)))
    with pytest.raises(ValueError, match="axis_angle"):
        g.axis_angle_to_matrix(jnp.ones((2, 4)))


def test_batched_and_vmapped_agree():
    rng = np.random.default_rng(9)
    w = jnp.asarray(rng.normal(size=(6, 3)), jnp.float32)
    np.testing.assert_allclose(
        np.asarray(jax.jit(g.axis_angle_to_matrix)(w)), np.asarray(jax.vmap(g.axis_angle_to_matrix)(w)), atol=1e-7
    )
    R = jax.jit(g.axis_angle_to_matrix)(w)
    np.testing.assert_allclose(
        np.asarray(jax.jit(g.matrix_to_axis_angle)(R)),
        np.asarray(jax.vmap(g.matrix_to_axis_angle)(R)),
        atol=1e-6,
    )


# ---------------------------------------------------------------- numpy and JAX: one geometry, two array kinds


def test_project_points_matches_the_pinhole_formula_in_float64():
    rng = np.random.default_rng(0)
    T = _random_T(rng)
    T[:3, 3] = [0.05, -0.02, 1.5]
    K, X = _K(), rng.uniform(-0.2, 0.2, (20, 3))
    cam = X @ T[:3, :3].T + T[:3, 3]
    expected = np.stack([K[0, 0] * cam[:, 0] / cam[:, 2] + K[0, 2], K[1, 1] * cam[:, 1] / cam[:, 2] + K[1, 2]], 1)
    uv = g.project_points(K, T, X)
    assert isinstance(uv, np.ndarray) and uv.dtype == np.float64 and uv.shape == (20, 2)
    np.testing.assert_allclose(uv, expected, rtol=0, atol=1e-9)
    # the reference's order of products ([K | 0] @ T @ X_h, its `reproj`) gives the same pixels to round-off
    x = (np.concatenate([K, np.zeros((3, 1))], 1) @ T) @ np.concatenate([X, np.ones((20, 1))], 1).T
    np.testing.assert_allclose(uv, (x[:2] / x[2:]).T, rtol=0, atol=1e-9)


def test_numpy_and_jax_inputs_give_the_same_geometry():
    """Every function of the module is one code path for both array kinds: numpy in, float64 numpy out; JAX in,
    JAX out (float64 here under x64), equal to round-off. A numpy-only copy that drifted would fail this."""
    rng = np.random.default_rng(1)
    T0, T1 = _random_T(rng), _random_T(rng)
    K, X = _K(), rng.normal(size=(12, 3)) + [0.0, 0.0, 6.0]
    R0, R1 = T0[:3, :3], T1[:3, :3]
    q = rng.normal(size=(5, 4))
    cases = {
        "invert": (g.invert, (T0,)),
        "relative_pose": (g.relative_pose, (T1, T0)),
        "transform_points": (g.transform_points, (T0, X)),
        "project_points": (g.project_points, (K, np.eye(4), X)),
        "rotation_error_deg": (g.rotation_error_deg, (R0, R1)),
        "quat_wxyz_to_matrix": (g.quat_wxyz_to_matrix, (q,)),
        "matrix_to_quat_wxyz": (g.matrix_to_quat_wxyz, (np.stack([R0, R1]),)),
        "camera_center": (g.camera_center, (T0,)),
    }
    with jax.enable_x64(True):
        for name, (fn, args) in cases.items():
            out_np = fn(*args)
            out_jx = fn(*(jnp.asarray(a) for a in args))
            assert isinstance(out_np, np.ndarray) and not isinstance(out_np, jax.Array), name
            assert isinstance(out_jx, jax.Array), name
            np.testing.assert_allclose(out_np, np.asarray(out_jx), rtol=1e-12, atol=1e-12, err_msg=name)
    with pytest.raises(ValueError, match="zero or non-finite norm"):
        g.quat_wxyz_to_matrix(np.zeros(4))


def _wall_pair(z0=2.0, z1=2.0):
    """Camera 0 looks at a fronto-parallel wall at depth z0; camera 1 is camera 0 moved 0.1 m along x."""
    K = np.array([[50.0, 0.0, 31.5], [0.0, 50.0, 23.5], [0.0, 0.0, 1.0]])
    depth0 = np.full((48, 64), z0)
    depth1 = np.full((48, 64), z1)
    T_10 = np.eye(4)
    T_10[0, 3] = -0.1  # x_cam1 = x_cam0 - 0.1: the wall shifts by 50 * 0.1 / 2 = 2.5 px to the left
    return K, depth0, depth1, T_10


def test_warp_with_depth_and_the_occlusion_rule():
    K, d0, d1, T_10 = _wall_pair()
    kpts = np.array([[10.0, 10.0], [30.0, 20.0], [1.0, 5.0], [63.0, 40.0]])
    w, valid = g.warp_with_depth(kpts, d0, K, K, T_10, d1)
    np.testing.assert_allclose(w, kpts - [2.5, 0.0], atol=1e-12)
    # (1, 5) warps to x = -1.5 (outside view 1); the others are seen
    np.testing.assert_array_equal(valid, [True, True, False, True])
    # an occluder 30 % nearer, a surface 30 % farther, and background (depth 0) all fail the rule...
    for other in (0.7 * d1, 1.3 * d1, 0.0 * d1):
        _, v = g.warp_with_depth(kpts, d0, K, K, T_10, other)
        assert not v.any()
    # ...while 10 % off passes at the default 20 % and fails at 5 %
    _, v = g.warp_with_depth(kpts, d0, K, K, T_10, 1.1 * d1)
    np.testing.assert_array_equal(v, [True, True, False, True])
    _, v = g.warp_with_depth(kpts, d0, K, K, T_10, 1.1 * d1, rel_thr=0.05)
    assert not v.any()
    # no depth at the source pixel -> invalid; rel_thr=None skips the rule but keeps the bounds
    d0_hole = d0.copy()
    d0_hole[10, 10] = 0.0
    _, v = g.warp_with_depth(kpts, d0_hole, K, K, T_10, 0.0 * d1, rel_thr=None)
    np.testing.assert_array_equal(v, [False, True, False, True])
    # the same occlusion rule decides which object points a view sees
    X_obj = g.transform_points(g.invert(np.eye(4)), g.backproject(K, kpts, np.full(4, 2.0)))
    uv, seen = g.points_visible(X_obj, T_10, K, d1)
    np.testing.assert_allclose(uv, w, atol=1e-12)
    np.testing.assert_array_equal(seen, valid)
    _, seen = g.points_visible(X_obj, T_10, K, 0.7 * d1)
    assert not seen.any()


def test_sample_depth_lookup_modes(unchecked):
    depth = np.arange(12.0).reshape(3, 4) + 1.0
    kpts = np.array([[1.6, 0.4], [1.5, 1.5], [2.5, 0.0], [-0.6, 0.0], [np.nan, 1.0], [3.4, 2.4]])
    v, inside = g.sample_depth(depth, kpts, "round")
    np.testing.assert_array_equal(inside, [True, True, True, False, False, True])
    np.testing.assert_array_equal(v, [3.0, 11.0, 3.0, 0.0, 0.0, 12.0])  # half to even: 1.5 -> 2, 2.5 -> 2
    v, _ = g.sample_depth(depth, kpts, "floor")
    np.testing.assert_array_equal(v[:3], [2.0, 6.0, 3.0])
    vj, _ = g.sample_depth(jnp.asarray(depth), jnp.asarray(kpts), "round")
    np.testing.assert_array_equal(np.asarray(vj), [3.0, 11.0, 3.0, 0.0, 0.0, 12.0])
    with pytest.raises(ValueError, match="lookup must be"):
        g.sample_depth(depth, kpts, "nearest")
