"""Pose and point-cloud metrics on hand-made cases whose answers follow from geometry."""

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st
from onepose_jax.eval import metrics as M
from onepose_jax.ops import geometry as G
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])


def _pose(rotvec_deg=(0.0, 0.0, 0.0), t=(0.0, 0.0, 0.5)):
    """Pose from an axis-angle vector (degrees) built with scipy, independent of eval.metrics."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.deg2rad(rotvec_deg)).as_matrix()
    T[:3, 3] = t
    return T


def _lattice(half=0.05, n=5):
    g = np.linspace(-half, half, n)
    return np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)


def test_identity_pose_has_zero_errors():
    T = _pose((10.0, -20.0, 5.0), (0.1, 0.0, 0.7))
    pts = _lattice()
    assert M.pose_errors(T, T) == (0.0, 0.0)
    assert M.add_error(pts, T, T) == 0.0
    assert M.adds_error(pts, T, T) == 0.0
    assert M.proj2d_error(pts, T, T, K) == 0.0


@pytest.mark.parametrize("angle", [0.01, 0.5, 3.0, 45.0, 90.0, 135.0, 179.0])
def test_rotation_error_recovers_the_angle(angle):
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    T_gt = _pose((5.0, 10.0, -3.0))
    T_est = _pose(angle * axis) @ T_gt  # left-multiplied: R_est R_gt^T is the rotation by `angle`
    R_err, t_err = M.pose_errors(T_est, T_gt)
    assert R_err == pytest.approx(angle, abs=1e-6)
    assert np.isfinite(t_err)


def test_180_degree_flip_is_180_not_nan():
    R_flip = np.diag([1.0, -1.0, -1.0])
    assert G.rotation_error_deg(R_flip, np.eye(3)) == 180.0
    # rounding can push the trace just below -1; without the lower clamp arccos would be NaN
    assert G.rotation_error_deg(R_flip * (1 + 1e-12), np.eye(3)) == 180.0
    T = _pose((0.0, 180.0, 0.0))
    assert M.pose_errors(T, _pose())[0] == pytest.approx(180.0, abs=1e-9)


def test_trace_above_three_is_clamped_to_zero_error():
    # SPEC 4: min(trace, 3); a rotation with rounding slightly above trace 3 is 0 degrees, not NaN
    assert G.rotation_error_deg(np.eye(3) * (1 + 1e-12), np.eye(3)) == 0.0


def test_translation_error_units():
    T_gt = _pose(t=(0.0, 0.0, 1.0))
    T_est = _pose(t=(0.03, 0.04, 1.0))  # 5 cm off
    assert M.pose_errors(T_est, T_gt)[1] == pytest.approx(5.0, rel=1e-12)
    assert M.pose_errors(T_est, T_gt, unit="mm")[1] == pytest.approx(0.005, rel=1e-12)
    with pytest.raises(ValueError, match="unit"):
        M.pose_errors(T_est, T_gt, unit="inch")


def test_cm_degree_is_strict_and_needs_both():
    assert M.cm_degree_success(2.999, 2.999, 3)
    assert not M.cm_degree_success(3.0, 1.0, 3)  # R_err < k strictly
    assert not M.cm_degree_success(1.0, 3.0, 3)
    assert not M.cm_degree_success(0.5, 10.0, 5)  # both must pass
    assert not M.cm_degree_success(float("nan"), 0.0, 5)
    assert not M.cm_degree_success(float("inf"), float("inf"), 5)


def test_failed_frame_is_infinite_everywhere():
    T = _pose()
    pts = _lattice()
    assert M.pose_errors(None, T) == (float("inf"), float("inf"))
    assert M.add_error(pts, None, T) == float("inf")
    assert M.adds_error(pts, None, T) == float("inf")
    assert M.proj2d_error(pts, None, T, K) == float("inf")


def test_adds_of_symmetric_cube_rotated_90_is_zero_while_add_is_large():
    pts = _lattice(half=0.05, n=5)  # a lattice cube: invariant under 90 degrees about z
    T_gt = _pose()
    T_est = T_gt @ _pose((0.0, 0.0, 90.0), (0.0, 0.0, 0.0))  # rotate the object about its own z axis
    assert M.adds_error(pts, T_est, T_gt) == pytest.approx(0.0, abs=1e-12)
    # a 90-degree turn about z moves every point by sqrt(2) times its distance to the axis
    expected_add = np.mean(np.sqrt(2.0) * np.linalg.norm(pts[:, :2], axis=1))
    assert M.add_error(pts, T_est, T_gt) == pytest.approx(expected_add, rel=1e-9)
    assert expected_add > 0.1 * M.mesh_diameter(pts)  # ADD fails the 0.1 d test, ADD-S passes


def test_add_of_a_translation_is_its_length():
    pts = _lattice()
    T_gt = _pose((20.0, 0.0, 0.0))
    T_est = T_gt.copy()
    T_est[:3, 3] += [0.003, 0.0, 0.004]
    assert M.add_error(pts, T_est, T_gt) == pytest.approx(0.005, rel=1e-9)


def test_proj2d_of_a_sideways_shift():
    # points at depths z_i shifted by dx in x move by f * dx / z_i pixels
    pts = np.array([[0.0, 0.0, -0.1], [0.02, 0.01, 0.0], [-0.03, 0.0, 0.2]])
    T_gt = _pose(t=(0.0, 0.0, 0.8))
    T_est = _pose(t=(0.004, 0.0, 0.8))
    z = pts[:, 2] + 0.8
    assert M.proj2d_error(pts, T_est, T_gt, K) == pytest.approx(np.mean(500.0 * 0.004 / z), rel=1e-9)


def test_bad_poses_and_points_are_named(unchecked):
    with pytest.raises(ValueError, match="T_gt: expected a 4x4 or 3x4 rigid transform"):
        M.pose_errors(np.eye(4), np.eye(3))
    with pytest.raises(ValueError, match="T_est: rotation is not orthonormal"):
        M.pose_errors(np.diag([2.0, 2.0, 2.0, 1.0]), np.eye(4))
    with pytest.raises(ValueError, match="T_est: pose has non-finite"):
        M.pose_errors(np.full((4, 4), np.nan), np.eye(4))
    with pytest.raises(ValueError, match="model points"):
        M.add_error(np.zeros((0, 3)), np.eye(4), np.eye(4))
    with pytest.raises(ValueError, match="K must be 3x3"):
        M.proj2d_error(_lattice(), _pose(), _pose(), np.eye(4))


def test_rotation_helpers_agree_with_scipy():
    R = M.rotation_matrix([1.0, 2.0, -0.5], 37.0)
    rv = np.deg2rad(37.0) * np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    np.testing.assert_allclose(R, Rotation.from_rotvec(rv).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(M.pose_matrix(R, [1, 2, 3])[:3, 3], [1, 2, 3])


def test_mesh_diameter_of_a_box():
    corners = np.array([[x, y, z] for x in (0, 0.3) for y in (0, 0.2) for z in (0, 0.1)])
    assert M.mesh_diameter(np.vstack([corners, corners.mean(0)])) == pytest.approx(np.sqrt(0.14), rel=1e-12)


# ---------------------------------------------------------------- point clouds


def _box_distance(p, half):
    """Analytic distance from points to the surface of the origin-centred cube of half-side `half`."""
    q = np.abs(p) - half
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    inside = -np.max(q, axis=1)
    return np.where(np.all(q <= 0, axis=1), inside, outside)


def test_point_mesh_distance_is_exact_on_a_box():
    mesh = trimesh.creation.box((2.0, 2.0, 2.0))
    p = np.random.default_rng(0).uniform(-3, 3, (3000, 3))
    np.testing.assert_allclose(
        M.point_mesh_distance(p, mesh, max_pairs=5000), _box_distance(p, 1.0), atol=1e-12
    )


def test_point_mesh_distance_with_mixed_triangle_sizes():
    # a small cube (small faces) beside a large square plate (two big faces): the answer is the
    # smaller of the two analytic distances
    cube = trimesh.creation.box((0.2, 0.2, 0.2))
    plate = trimesh.Trimesh(
        vertices=[[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1]], faces=[[0, 1, 2], [0, 2, 3]]
    )
    mesh = trimesh.util.concatenate([cube, plate])
    p = np.random.default_rng(2).uniform(-1.5, 1.5, (2000, 3))
    to_plate = np.hypot(np.linalg.norm(np.maximum(np.abs(p[:, :2]) - 1.0, 0.0), axis=1), p[:, 2] + 1.0)
    expected = np.minimum(_box_distance(p, 0.1), to_plate)
    np.testing.assert_allclose(M.point_mesh_distance(p, mesh), expected, atol=1e-12)


def test_point_triangle_regions():
    # one triangle in z=0: above the face, beyond each vertex, beside each edge
    mesh = trimesh.Trimesh(vertices=[[0, 0, 0], [1, 0, 0], [0, 1, 0]], faces=[[0, 1, 2]], process=False)
    p = np.array(
        [
            [0.2, 0.2, 0.5],  # face: height
            [-1.0, -1.0, 0.0],  # vertex 0
            [2.0, -0.5, 0.0],  # vertex 1
            [-0.2, 3.0, 0.0],  # vertex 2
            [0.5, -2.0, 1.0],  # edge 0-1
            [-2.0, 0.5, 0.0],  # edge 0-2
            [1.0, 1.0, 0.0],  # edge 1-2
        ]
    )
    expected = [0.5, np.sqrt(2), np.hypot(1.0, 0.5), np.hypot(0.2, 2.0), np.sqrt(5.0), 2.0, np.sqrt(0.5)]
    np.testing.assert_allclose(M.point_mesh_distance(p, mesh), expected, atol=1e-12)


def test_point_mesh_distance_matches_brute_force_on_a_sphere():
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.1)
    p = np.random.default_rng(1).uniform(-0.2, 0.2, (200, 3))
    tri = mesh.triangles
    # independent check: dense barycentric samples of every triangle give an upper bound within h
    u, v = np.meshgrid(np.linspace(0, 1, 41), np.linspace(0, 1, 41))
    keep = (u + v) <= 1
    u, v = u[keep], v[keep]
    dense = (tri[:, None, 0] + u[None, :, None] * (tri[:, None, 1] - tri[:, None, 0])
             + v[None, :, None] * (tri[:, None, 2] - tri[:, None, 0])).reshape(-1, 3)  # fmt: skip
    upper = cKDTree(dense).query(p)[0]
    exact = M.point_mesh_distance(p, mesh)
    edge = np.linalg.norm(tri[:, 1] - tri[:, 0], axis=1).max()
    assert np.all(exact <= upper + 1e-12)
    assert np.all(upper - exact <= edge / 40)


def test_accuracy_fractions_at_known_offsets():
    mesh = trimesh.creation.box((0.2, 0.2, 0.2))
    offsets_mm = np.array([0.5, 2.0, 4.0, 10.0])
    pts = np.stack([np.array([0.02, -0.03, 0.1 + d / 1000.0]) for d in offsets_mm])  # above the top face
    acc = M.point_cloud_accuracy(pts, mesh)
    assert acc == {1.0: 0.25, 3.0: 0.5, 5.0: 0.75}


def test_completeness_of_half_a_square():
    # a 0.2 m square in z=0; the reconstruction is a 0.5 mm grid over x <= x_last (about half)
    mesh = trimesh.Trimesh(
        vertices=[[0, 0, 0], [0.2, 0, 0], [0.2, 0.2, 0], [0, 0.2, 0]], faces=[[0, 1, 2], [0, 2, 3]]
    )
    step = 0.0005
    gx, gy = np.arange(0.0, 0.1, step), np.arange(0.0, 0.2 + 1e-9, step)
    pts = np.stack(np.meshgrid(gx, gy, [0.0], indexing="ij"), -1).reshape(-1, 3)
    x_last = gx[-1]
    comp = M.point_cloud_completeness(pts, mesh, thresholds_mm=(1.0, 5.0), num_samples=20000, seed=3)
    # the same seeded samples: one beyond the last grid column is covered within k iff dx^2 + dy^2 < k^2
    # with the nearest row at dy <= step / 2, which brackets the answer exactly
    sx = M.sample_surface(mesh, 20000, seed=3)[:, 0]
    for k in (1.0, 5.0):
        r = k / 1000.0
        assert np.mean(sx < x_last + np.sqrt(r**2 - (step / 2) ** 2)) <= comp[k] <= np.mean(sx < x_last + r)
    assert abs(comp[1.0] - 0.5) < 0.03  # and it is about half
    assert comp == M.point_cloud_completeness(pts, mesh, thresholds_mm=(1.0, 5.0), num_samples=20000, seed=3)
    # perfect reconstruction of the same seeded samples is complete
    samples = M.sample_surface(mesh, 5000, seed=7)
    assert M.point_cloud_completeness(samples, mesh, num_samples=5000, seed=7) == {
        1.0: 1.0,
        3.0: 1.0,
        5.0: 1.0,
    }


def test_surface_samples_are_area_uniform():
    small = trimesh.creation.box((1.0, 1.0, 1.0))
    big = trimesh.creation.box((np.sqrt(3.0), np.sqrt(3.0), np.sqrt(3.0)))
    big.apply_translation([10.0, 0.0, 0.0])
    both = trimesh.util.concatenate([small, big])  # surface areas 6 and 18
    s = M.sample_surface(both, 20000, seed=0)
    assert abs(np.mean(s[:, 0] > 5.0) - 0.75) < 0.015  # std 0.003


def test_empty_point_clouds_are_zero_not_errors():
    mesh = trimesh.creation.box((0.1, 0.1, 0.1))
    empty = np.zeros((0, 3))
    assert M.point_mesh_distance(empty, mesh).shape == (0,)
    assert M.point_cloud_accuracy(empty, mesh) == {1.0: 0.0, 3.0: 0.0, 5.0: 0.0}
    assert M.point_cloud_completeness(empty, mesh) == {1.0: 0.0, 3.0: 0.0, 5.0: 0.0}
    with pytest.raises(ValueError, match=r"\[N, 3\]"):
        M.point_cloud_accuracy(np.zeros((4, 2)), mesh)


def test_point_cloud_metrics_record():
    mesh = trimesh.creation.box((0.2, 0.2, 0.2))
    pts = np.array([[0.0, 0.0, 0.1005], [0.0, 0.0, 0.104], [0.0, 0.0, 0.3]])  # 0.5, 4 and 200 mm off
    rec = M.point_cloud_metrics(pts, mesh, thresholds_mm=(1.0, 5.0), num_samples=1000)
    assert rec["num_points"] == 3 and rec["median_dist_mm"] == pytest.approx(4.0, rel=1e-9)
    assert rec["acc@1mm"] == pytest.approx(1 / 3) and rec["acc@5mm"] == pytest.approx(2 / 3)
    assert rec["comp@5mm"] < 0.01  # three points cover almost none of the surface
    empty = M.point_cloud_metrics(np.zeros((0, 3)), mesh)
    assert empty["num_points"] == 0 and np.isnan(empty["median_dist_mm"]) and empty["acc@1mm"] == 0.0


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.floats(-np.pi, np.pi), min_size=3, max_size=3),
    st.lists(st.floats(-1, 1), min_size=3, max_size=3),
)
def test_rotation_error_is_the_relative_angle(rv_delta, rv_gt):
    R_gt = Rotation.from_rotvec(rv_gt).as_matrix()
    delta = Rotation.from_rotvec(rv_delta)
    R_est = delta.as_matrix() @ R_gt
    err = G.rotation_error_deg(R_est, R_gt)
    assert np.isfinite(err) and 0.0 <= err <= 180.0
    assert err == pytest.approx(np.rad2deg(delta.magnitude()), abs=1e-5)
    assert G.rotation_error_deg(R_gt, R_est) == pytest.approx(err, abs=1e-9)  # symmetric
