"""COLMAP import on synthetic pycolmap models written here: poses, box frames, undistortion, clear refusals."""

import cv2
import numpy as np
import pycolmap
import pytest
from onepose_jax.data import colmap_import as ci
from onepose_jax.data import onepose as op
from onepose_jax.data.arkit import box_corners_from_extents

W, H = 320, 240
EXTENTS = np.array([0.2, 0.1, 0.15])


def _cam_from_world(k):
    """A camera 0.8 units from the origin looking at it, as a 3x4 [R|t] (OpenCV axes)."""
    a = 0.6 * k
    c = 0.8 * np.array([np.cos(a), np.sin(a), 0.4])
    z = -c / np.linalg.norm(c)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    R_wc = np.stack([x, np.cross(z, x), z], axis=1)
    return np.concatenate([R_wc.T, (-R_wc.T @ c)[:, None]], axis=1)


def _model(tmp_path, model="PINHOLE", params=(300.0, 310.0, 159.5, 119.5), fmt="bin", n=3,
           world_corners=None, dist=None, radius=5):
    """Write a COLMAP model and images in which discs mark the (distorted) projections of world_corners."""
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera.create_from_model_name(1, model, 300.0, W, H)
    cam.params = list(params)
    rec.add_camera_with_trivial_rig(cam)
    K = np.asarray(cam.calibration_matrix())
    (tmp_path / "images").mkdir()
    for k in range(n):
        M = _cam_from_world(k)
        name = f"img{[2, 10, 1][k % 3]}_{k}.png" if n <= 3 else f"{k}.png"
        rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=1, image_id=k + 1), pycolmap.Rigid3d(M))
        img = np.full((H, W, 3), 40, np.uint8)
        if world_corners is not None:
            rvec, _ = cv2.Rodrigues(M[:, :3])
            uv, _ = cv2.projectPoints(world_corners, rvec, M[:, 3], K, np.asarray(dist if dist else [0.0] * 4))
            for u, v in uv.reshape(-1, 2):
                cv2.circle(img, (int(round(u)), int(round(v))), radius, (255, 255, 255), -1)
        cv2.imwrite(str(tmp_path / "images" / name), img)
    d = tmp_path / "model"
    d.mkdir()
    rec.write_binary(str(d)) if fmt == "bin" else rec.write_text(str(d))
    return d, tmp_path / "images", K


def _frame_order(n=3):
    names = [f"img{[2, 10, 1][k % 3]}_{k}.png" for k in range(n)]
    return sorted(range(n), key=lambda k: op.natural_key(names[k]))  # img1_2, img2_0, img10_1


@pytest.mark.parametrize("fmt", ["bin", "txt"])
def test_corners_in_world_frame(tmp_path, fmt):
    corners = box_corners_from_extents(EXTENTS) + [0.01, -0.02, 0.0]
    model, images, K = _model(tmp_path, fmt=fmt)
    seq = ci.import_colmap(model, images, tmp_path / "obj" / "thing-1", corners, metres_per_unit=0.5)
    assert seq.names == ("0", "1", "2")
    np.testing.assert_array_equal(op.read_box(tmp_path / "obj"), corners * 0.5)
    src = (tmp_path / "obj" / "thing-1" / ci.SOURCE_NAMES).read_text().split()
    assert src == ["0", "img1_2.png", "1", "img2_0.png", "2", "img10_1.png"]
    for j, k in enumerate(_frame_order()):
        T = np.eye(4)
        T[:3] = _cam_from_world(k)
        T[:3, 3] *= 0.5
        np.testing.assert_allclose(seq.T_cam_obj[j], T, rtol=0, atol=1e-9)
        np.testing.assert_array_equal(seq.K_full[j], K)


def test_box_pose_and_undistortion(tmp_path):
    R_wo, _ = cv2.Rodrigues(np.array([0.1, 0.2, -0.3]))
    box = ci.BoxPose(center=np.array([0.02, 0.01, -0.01]), extents=EXTENTS, rotation=R_wo)
    world_corners = box_corners_from_extents(EXTENTS) @ R_wo.T + box.center
    dist = [-0.3, 0.05, 0.002, -0.001]
    model, images, K = _model(tmp_path, "OPENCV", (300.0, 310.0, 159.5, 119.5, *dist),
                              world_corners=world_corners, dist=dist)
    seq = ci.import_colmap(model, images, tmp_path / "o" / "s", box)
    np.testing.assert_array_equal(op.read_box(tmp_path / "o"), box_corners_from_extents(EXTENTS))
    corners = box_corners_from_extents(EXTENTS)
    for j, k in enumerate(_frame_order()):
        T = np.eye(4)
        T[:3] = _cam_from_world(k)
        T_wo = np.eye(4)
        T_wo[:3, :3], T_wo[:3, 3] = R_wo, box.center
        np.testing.assert_allclose(seq.T_cam_obj[j], T @ T_wo, rtol=0, atol=1e-9)
        # after undistortion the discs sit where the pinhole K projects the corners
        full = cv2.imread(str(seq.full_image_paths[j]))
        uv = seq.reproj_box[j]
        x = (K @ (seq.T_cam_obj[j][:3, :3] @ corners.T + seq.T_cam_obj[j][:3, 3:])).T
        np.testing.assert_allclose(uv, x[:, :2] / x[:, 2:], rtol=0, atol=1e-9)
        inside = np.all((uv > 4) & (uv < [W - 5, H - 5]), axis=1)
        assert inside.sum() >= 4
        for u, v in uv[inside]:
            assert full[int(round(v)), int(round(u))].min() > 200


@pytest.mark.parametrize("mode", ["undistort", "ignore"])
def test_undistortion_moves_edge_markers_to_pinhole_projections(tmp_path, mode):
    # markers whose pinhole projections sit near the image corners, where k1 = -0.3 shifts them ~10 px
    K = np.array([[300.0, 0.0, 159.5], [0.0, 310.0, 119.5], [0.0, 0.0, 1.0]])
    pix = np.array([[40.0, 30.0], [280.0, 30.0], [40.0, 210.0], [280.0, 210.0], [160.0, 120.0]])
    M = _cam_from_world(0)
    X_cam = np.concatenate([(pix - K[:2, 2]) / [K[0, 0], K[1, 1]], np.ones((5, 1))], axis=1) * 0.8
    X_world = (X_cam - M[:, 3]) @ M[:, :3]  # R^T (X - t)
    dist = [-0.3, 0.05, 0.0, 0.0]
    model, images, _ = _model(tmp_path, "OPENCV", (300.0, 310.0, 159.5, 119.5, *dist), n=1,
                              world_corners=X_world, dist=dist, radius=2)
    seq = ci.import_colmap(model, images, tmp_path / "o" / "s", box_corners_from_extents(EXTENTS), distortion=mode)
    full = cv2.imread(str(seq.full_image_paths[0]))
    bright = [full[int(v), int(u)].min() > 100 for u, v in pix]
    assert all(bright) if mode == "undistort" else bright == [False] * 4 + [True]


def test_distortion_ignored_or_refused(tmp_path):
    model, images, _ = _model(tmp_path, "SIMPLE_RADIAL", (300.0, 159.5, 119.5, 0.05), n=1)
    corners = box_corners_from_extents(EXTENTS)
    with pytest.raises(op.CaptureError, match=r"camera 1 \(SIMPLE_RADIAL.*lens distortion"):
        ci.import_colmap(model, images, tmp_path / "o" / "a", corners, distortion="refuse")
    seq = ci.import_colmap(model, images, tmp_path / "o" / "b", corners, distortion="ignore")
    assert np.array_equal(cv2.imread(str(seq.full_image_paths[0])), cv2.imread(str(images / "img2_0.png")))


def test_fisheye_with_distortion_is_refused(tmp_path):
    model, images, _ = _model(tmp_path, "OPENCV_FISHEYE", (300.0, 300.0, 159.5, 119.5, 0.1, 0.0, 0.0, 0.0), n=1)
    with pytest.raises(op.CaptureError, match="cannot undistort the OPENCV_FISHEYE model"):
        ci.import_colmap(model, images, tmp_path / "o" / "a", box_corners_from_extents(EXTENTS))


def test_zero_distortion_passes_as_pinhole():
    cam = pycolmap.Camera.create_from_model_name(1, "RADIAL", 250.0, W, H)
    K, dist = ci.camera_intrinsics(cam, "refuse")
    assert dist is None and K[0, 0] == 250.0


def test_bad_inputs_are_named(tmp_path):
    model, images, _ = _model(tmp_path, n=1)
    corners = box_corners_from_extents(EXTENTS)
    with pytest.raises(op.CaptureError, match="8x3"):
        ci.import_colmap(model, images, tmp_path / "o" / "a", corners[:4])
    cv2.imwrite(str(images / "img2_0.png"), np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(op.CaptureError, match=r"img2_0\.png: image is 10x10, camera 1 is 320x240"):
        ci.import_colmap(model, images, tmp_path / "o" / "a", corners)
    (images / "img2_0.png").unlink()
    with pytest.raises(op.CaptureError, match=r"img2_0\.png: missing or unreadable image"):
        ci.import_colmap(model, images, tmp_path / "o" / "a", corners)
    with pytest.raises(op.CaptureError, match="does not exist"):
        ci.import_colmap(tmp_path / "nope", images, tmp_path / "o" / "a", corners)
    # a box around the camera: every corner can't be in front of it
    with pytest.warns(UserWarning, match="behind the camera"), pytest.raises(op.CaptureError, match="no usable"):
        ci.import_colmap(model, images, tmp_path / "o" / "a", corners * 20)
