"""The renderer's images agree with the pinhole model K[R|t]: masks, depth, crops, poses."""

import cv2
import numpy as np
import pytest
from onepose_jax.data.crop import crop_from_corners
from onepose_jax.data.objects import ObjectSpec, build_object
from onepose_jax.data.raycast import raycast_depth
from onepose_jax.data.render import (
    Drawable,
    Lighting,
    Renderer,
    gl_projection,
    linearize_depth,
)
from onepose_jax.data.scenes import look_at

W, H = 160, 120
K = np.array([[150.0, 0.0, 79.3], [0.0, 152.0, 60.8], [0.0, 0.0, 1.0]])  # off-centre, non-square on purpose
SPECS = [ObjectSpec("box", "box", 0.12, "photo:astronaut", aspect=(1.0, 0.7, 0.5)),
         ObjectSpec("sphere", "sphere", 0.1, "lowtex:coffee"),
         ObjectSpec("duck", "mesh:duck", 0.15, "asset"),
         ObjectSpec("mug", "mug", 0.12, "plain")]
# Depth tolerance. The depth buffer holds 24-bit window depth; one step there is
# dz = z^2 (1/near - 1/far) 2^-24 = 0.4^2 * 50 * 6e-8 = 0.5 um at 0.4 m (near 0.02 m, far 20 m), and
# float32 vertex transforms add about 1e-7 relative. 5 um is ten times both; a half-pixel shift or a
# wrong linearisation would be off by millimetres.
DEPTH_TOL_M = 5e-6


@pytest.fixture(scope="module")
def renderer():
    r = Renderer()
    yield r
    r.release()


def _poses(n, seed, radius):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        az, el = rng.uniform(0, 2 * np.pi), rng.uniform(-0.3, 1.2)
        d = radius * rng.uniform(2.5, 3.5)
        c = d * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        out.append(look_at(c, rng.normal(0, 0.01, 3), roll=rng.uniform(-0.5, 0.5)))
    return out


def _world(model):
    """Per part: vertices [V,3], normals [V,3] in the object frame; all triangles [F,3,3]."""
    verts, normals, tris = [], [], []
    for mesh, _, T in model.parts:
        v = mesh.vertices @ T[:3, :3].T + T[:3, 3]
        verts.append(v)
        normals.append(mesh.normals @ T[:3, :3].T)
        tris.append(v[mesh.faces])
    return np.concatenate(verts), np.concatenate(normals), np.concatenate(tris)


def _visible_vertices(T, verts, normals, tris):
    """Pixels [n,2] and camera z [n] of vertices facing the camera and not hidden by another triangle."""
    Xc = verts @ T[:3, :3].T + T[:3, 3]
    facing = np.einsum("nk,nk->n", normals @ T[:3, :3].T, -Xc / np.linalg.norm(Xc, axis=1, keepdims=True)) > 0.2
    uv = Xc @ K.T
    uv = uv[:, :2] / uv[:, 2:]
    inside = (uv[:, 0] > 1) & (uv[:, 0] < W - 2) & (uv[:, 1] > 1) & (uv[:, 1] < H - 2)
    keep = np.nonzero(facing & inside)[0]
    hit = raycast_depth(K, T, tris, uv[keep])
    # the first hit along the ray through the vertex is the vertex itself (up to float error)
    unhidden = hit >= Xc[keep, 2] * (1 - 1e-6) - 1e-7
    return uv[keep[unhidden]], Xc[keep[unhidden], 2]


@pytest.mark.parametrize("spec", SPECS, ids=lambda s: s.name)
def test_visible_vertices_fall_in_mask_and_depth_matches_ray_cast(renderer, spec):
    model = build_object(spec)
    verts, normals, tris = _world(model)
    items = [Drawable(m, mat, T, 1) for m, mat, T in model.parts]
    checked = 0
    for T in _poses(3, 7, 0.5 * np.linalg.norm(model.extent)):
        out = renderer.render(items, K, T, (W, H), Lighting())
        mask = out.label == 1
        uv, z = _visible_vertices(T, verts, normals, tris)
        assert len(uv) >= 3
        px = np.rint(uv).astype(int)
        # 1 px boundary: a vertex on the silhouette may round to the pixel just outside it
        grown = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        assert grown[px[:, 1], px[:, 0]].all()
        # depth at the nearest pixel centre against an exact CPU ray cast through that same centre
        inner = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        sel = inner[px[:, 1], px[:, 0]]
        ref = raycast_depth(K, T, tris, px[sel].astype(float))
        got = out.depth[px[sel, 1], px[sel, 0]].astype(np.float64)
        assert np.all(ref > 0)
        np.testing.assert_allclose(got, ref, rtol=0, atol=DEPTH_TOL_M)
        checked += int(sel.sum())
    assert checked >= 3


def test_mask_is_exactly_the_pixel_centres_inside_the_projected_box(renderer):
    # For a convex box the silhouette is the convex hull of its projected corners: every pixel centre
    # inside it is drawn, every one outside is not, up to the rasteriser's vertex snapping (llvmpipe keeps
    # 8 subpixel bits: 1/256 px). A half-pixel shift of the principal point fails by thousands of pixels.
    model = build_object(SPECS[0])
    items = [Drawable(m, mat, T, 1) for m, mat, T in model.parts]
    ys, xs = np.mgrid[0:H, 0:W]
    centres = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float32)
    for T in _poses(4, 3, 0.5 * np.linalg.norm(model.extent)):
        mask = renderer.render(items, K, T, (W, H), Lighting()).label == 1
        X = model.box3d_corners @ T[:3, :3].T + T[:3, 3]
        uv = X @ K.T
        hull = cv2.convexHull((uv[:, :2] / uv[:, 2:]).astype(np.float32))
        dist = np.array([cv2.pointPolygonTest(hull, tuple(map(float, c)), True) for c in centres]).reshape(H, W)
        snap = 1.0 / 256
        assert mask[dist > snap].all()
        assert not mask[dist < -snap].any()


def test_depth_linearisation_inverts_the_projection():
    near, far = 0.05, 8.0
    P = gl_projection(K, W, H, near, far)
    z = np.array([0.05, 0.1, 0.37, 1.0, 7.99])
    clip = P @ np.stack([np.zeros(5), np.zeros(5), z, np.ones(5)])
    d_window = 0.5 * (clip[2] / clip[3]) + 0.5
    np.testing.assert_allclose(linearize_depth(d_window[None], near, far)[0], z, rtol=1e-6)
    assert linearize_depth(np.ones((1, 1)), near, far)[0, 0] == 0.0  # cleared depth: nothing drawn


def test_crop_render_agrees_with_full_frame_through_crop_affine(renderer):
    model = build_object(SPECS[2])
    items = [Drawable(m, mat, T, 1) for m, mat, T in model.parts]
    rng = np.random.default_rng(0)
    for T in _poses(3, 11, 0.5 * np.linalg.norm(model.extent)):
        X = model.box3d_corners @ T[:3, :3].T + T[:3, 3]
        uv = X @ K.T
        bc = crop_from_corners(uv[:, :2] / uv[:, 2:], 128)
        K_crop = bc.intrinsics(K)
        # the same 3D point projects to A applied to its full-image pixel
        P = rng.uniform(-0.05, 0.05, (50, 3)) @ T[:3, :3].T + T[:3, 3]
        full_px = (P @ K.T)[:, :2] / P[:, 2:]
        crop_px = (P @ K_crop.T)[:, :2] / P[:, 2:]
        np.testing.assert_allclose(crop_px, bc.corners_to_crop(full_px), atol=1e-9)
        # the crop rendered with K_crop is the full-frame render warped by A (masks agree but for edges)
        full = renderer.render(items, K, T, (W, H), Lighting()).label == 1
        crop = renderer.render(items, K_crop, T, (128, 128), Lighting()).label == 1
        warped = cv2.warpAffine(full.astype(np.uint8), bc.A, (128, 128), flags=cv2.INTER_NEAREST) > 0
        iou = (crop & warped).sum() / (crop | warped).sum()
        assert iou > 0.9, iou


def test_bad_inputs_are_named(renderer):
    model = build_object(SPECS[0])
    items = [Drawable(m, mat, T, 1) for m, mat, T in model.parts]
    with pytest.raises(ValueError, match="K must be"):
        renderer.render(items, np.eye(4), np.eye(4), (W, H), Lighting())
    with pytest.raises(ValueError, match="T_cam_world"):
        renderer.render(items, K, np.eye(3), (W, H), Lighting())
    with pytest.raises(ValueError, match="size_m"):
        ObjectSpec("big", "box", 0.5)
    with pytest.raises(ValueError, match="unknown shape"):
        ObjectSpec("x", "teapot", 0.1)


def test_mask_excludes_occluder_and_depth_is_the_nearest_surface(renderer):
    from onepose_jax.data.render import Material, Mesh

    model = build_object(SPECS[0])
    items = [Drawable(m, mat, T, 1) for m, mat, T in model.parts]
    T = _poses(1, 5, 0.5 * np.linalg.norm(model.extent))[0]
    alone = renderer.render(items, K, T, (W, H), Lighting())
    # a thin quad halfway between the camera and the object, facing the camera, labelled 3
    centre_cam = T[:3, 3]  # the object origin in the camera frame
    quad = Mesh(np.array([[-0.01, -0.2, 0], [0.01, -0.2, 0], [0.01, 0.2, 0], [-0.01, 0.2, 0]]),
                np.tile([0.0, 0.0, -1.0], (4, 1)), np.zeros((4, 2)), np.array([[0, 1, 2], [0, 2, 3]]))
    T_cam_quad = np.eye(4)
    T_cam_quad[:3, 3] = 0.5 * centre_cam
    T_world_quad = np.linalg.inv(T) @ T_cam_quad
    both = renderer.render(items + [Drawable(quad, Material(), T_world_quad, 3)], K, T, (W, H), Lighting())
    hidden = alone.label == 1
    occ = both.label == 3
    assert (occ & hidden).sum() > 20  # the quad really covers part of the object
    np.testing.assert_array_equal(both.label == 1, hidden & ~occ)
    np.testing.assert_allclose(both.depth[occ], 0.5 * centre_cam[2], rtol=1e-5)
    np.testing.assert_array_equal(both.depth[both.label == 1], alone.depth[both.label == 1])


def test_labels_and_depth_are_cleared_between_renders_and_color_only_gives_the_same_colour(renderer):
    model = build_object(SPECS[1])
    items = [Drawable(m, mat, T, 2) for m, mat, T in model.parts]
    T0, T1 = _poses(2, 13, 0.5 * np.linalg.norm(model.extent))
    first = renderer.render(items, K, T0, (W, H), Lighting(), background=(0.2, 0.1, 0.05))
    assert (first.label == 2).sum() > 100
    # nothing drawn: the previous frame's labels and depth must not survive (label 0 is "nothing")
    empty = renderer.render([], K, T1, (W, H), Lighting(), background=(0.9, 0.9, 0.9))
    assert not empty.label.any() and not empty.depth.any()
    assert (empty.color == round(0.9 * 255)).all()
    for ss in (1, 2):
        full = renderer.render(items, K, T1, (W, H), Lighting(), supersample=ss)
        only = renderer.render(items, K, T1, (W, H), Lighting(), supersample=ss, color_only=True)
        assert only.depth is None and only.label is None
        np.testing.assert_array_equal(only.color, full.color)
        assert full.color.flags.c_contiguous and full.color.shape == (H, W, 3)
    # the 1x depth and labels of a supersampled render are those of a plain render
    plain = renderer.render(items, K, T1, (W, H), Lighting())
    np.testing.assert_array_equal(full.label, plain.label)
    np.testing.assert_array_equal(full.depth, plain.depth)


def test_a_renderer_keeps_working_beside_another_one_made_and_released(renderer):
    model = build_object(SPECS[3])
    items = [Drawable(m, mat, T, 1) for m, mat, T in model.parts]
    T = _poses(1, 17, 0.5 * np.linalg.norm(model.extent))[0]
    before = renderer.render(items, K, T, (W, H), Lighting())
    other = Renderer()  # becomes the current context
    other_out = other.render(items, K, T, (2 * W, 2 * H), Lighting())
    between = renderer.render(items, K, T, (W, H), Lighting())  # interleaved with a live second context
    other.release()  # leaves no context current
    after = renderer.render(items, K, T, (W, H), Lighting())
    for out in (between, after):
        np.testing.assert_array_equal(out.color, before.color)
        np.testing.assert_array_equal(out.label, before.label)
    assert other_out.color.shape == (2 * H, 2 * W, 3) and (other_out.label == 1).any()
