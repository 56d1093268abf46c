"""ARKit import on a small synthetic capture written here: file formats, pose convention, crops, frame indexing."""

import warnings

import cv2
import numpy as np
import pytest
from onepose_jax.data import arkit
from onepose_jax.data import onepose as op
from onepose_jax.data.crop import crop_from_corners

K = np.array([[300.0, 0.0, 159.5], [0.0, 310.0, 119.5], [0.0, 0.0, 1.0]])
W, H = 320, 240
EXTENTS = np.array([0.12, 0.08, 0.10])


def _quat_wxyz(R):
    rvec, _ = cv2.Rodrigues(R)
    angle = np.linalg.norm(rvec)
    axis = rvec.ravel() / angle if angle > 0 else np.zeros(3)
    return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])


def _look_at(center, target):
    """World <- camera rotation (OpenCV axes: x right, y down, z forward) of a camera at center facing target."""
    z = target - center
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def _capture(tmp_path, away=(), frames_as="folder"):
    """Capture folder with 4 frames; cameras in ``away`` look 80 degrees off the object (box out of range)."""
    cap = tmp_path / "obj" / "cup-annotate"
    cap.mkdir(parents=True)
    R_wo, _ = cv2.Rodrigues(np.array([0.2, -0.4, 0.9]))
    p_wo = np.array([0.3, -0.2, 0.1])
    T_wo = np.eye(4)
    T_wo[:3, :3], T_wo[:3, 3] = R_wo, p_wo
    (cap / "Box.txt").write_text(
        "bbox_position_x,bbox_position_y,bbox_position_z,bbox_extent_x,bbox_extent_y,bbox_extent_z,"
        "bbox_orientation_w,bbox_orientation_x,bbox_orientation_y,bbox_orientation_z\n"
        + ",".join(repr(float(v)) for v in [*p_wo, *EXTENTS, *(-_quat_wxyz(R_wo))]) + "\n")  # -q: same rotation
    (cap / "intrinsics.txt").write_text(f"fx: {K[0, 0]}\nfy: {K[1, 1]}\ncx: {K[0, 2]}\ncy: {K[1, 2]}")
    lines, T_wc_cv, images = ["# timestamp, tx, ty, tz, qw, qx, qy, qz"], [], []
    corners = arkit.box_corners_from_extents(EXTENTS)
    for k in range(4):
        a = 0.5 * k
        c = p_wo + 0.6 * np.array([np.cos(a), np.sin(a), 0.3])
        target = p_wo + (np.array([0.0, 0.0, 5.0]) if k in away else 0.0)
        R_cv = _look_at(c, target)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R_cv, c
        T_wc_cv.append(T)
        R_arkit = R_cv @ np.diag([1.0, -1.0, -1.0])
        lines.append(", ".join(repr(float(v)) for v in [0.1 * k, *c, *_quat_wxyz(R_arkit)]))
        yy, xx = np.mgrid[0:H, 0:W]
        img = np.stack([xx * 0.15 + 10 * k, yy * 0.2, np.full((H, W), 30.0)], -1).astype(np.uint8)
        uv = arkit.project_points(K, np.linalg.inv(T) @ T_wo, corners)
        for u, v in uv:
            if abs(u) < 1e4 and abs(v) < 1e4:
                cv2.circle(img, (int(round(u)), int(round(v))), 4, (255, 255, 255), -1)
        images.append(img)
    (cap / "ARposes.txt").write_text("\n".join(lines) + "\n")
    if frames_as == "folder":
        (cap / "frames").mkdir()
        for k, img in enumerate(images):
            cv2.imwrite(str(cap / "frames" / f"{k}.png"), img)
    else:
        vw = cv2.VideoWriter(str(cap / "Frames.m4v"), cv2.VideoWriter_fourcc(*"mp4v"), 10, (W, H))
        assert vw.isOpened()
        for img in images:
            vw.write(img)
        vw.release()
    return cap, T_wo, T_wc_cv, images


def _expected_pose(T_wo, T_wc):
    return np.linalg.inv(T_wc) @ T_wo


def test_import_from_frame_folder(tmp_path):
    cap, T_wo, T_wc, images = _capture(tmp_path)
    out = tmp_path / "obj" / "cup-1"
    seq = arkit.import_arkit(cap, out, frames=cap / "frames")
    assert seq.names == ("0", "1", "2", "3")
    corners = op.read_box(tmp_path / "obj")
    np.testing.assert_array_equal(corners[[0, 6]], [-EXTENTS / 2, EXTENTS / 2])
    np.testing.assert_array_equal(corners[2], EXTENTS / 2 * [1, -1, 1])
    np.testing.assert_array_equal(seq.K_full, np.broadcast_to(K, (4, 3, 3)))
    np.testing.assert_array_equal(op.read_intrinsics_txt(out / "intrinsics.txt"), K)
    for k in range(4):
        T = _expected_pose(T_wo, T_wc[k])
        np.testing.assert_allclose(seq.T_cam_obj[k], T, rtol=0, atol=1e-9)
        uv_full = (K @ (T[:3, :3] @ corners.T + T[:3, 3:])).T
        uv_full = uv_full[:, :2] / uv_full[:, 2:]
        np.testing.assert_allclose(seq.reproj_box[k], uv_full, rtol=0, atol=1e-6)
        assert np.array_equal(cv2.imread(str(seq.full_image_paths[k])), images[k])
        # the crop spans the integer box's width: with truncated box ends the leftmost/rightmost corners land
        # less than one source pixel (512 / width crop pixels) right of the crop's left/right edge
        uv_crop = (seq.K_crop[k] @ (T[:3, :3] @ corners.T + T[:3, 3:])).T
        uv_crop = uv_crop[:, :2] / uv_crop[:, 2:]
        width = np.trunc(uv_full[:, 0]).max() - np.trunc(uv_full[:, 0]).min()
        assert 0 <= uv_crop[:, 0].min() < 512 / width and 512 <= uv_crop[:, 0].max() < 512 + 512 / width
        crop_img = cv2.imread(str(seq.image_paths[k]))
        assert crop_img.shape == (512, 512, 3)
        assert np.array_equal(crop_img, crop_from_corners(uv_full, 512).image(images[k]))
        # each drawn corner disc shows up where K_crop projects the corner (corners on the box border may
        # fall on the row/column the reference's cut excludes, x1 and y1)
        x0, y0 = np.trunc(uv_full).min(0)
        x1, y1 = np.trunc(uv_full).max(0)
        inner = np.all((uv_full > [x0 + 2, y0 + 2]) & (uv_full < [x1 - 2, y1 - 2]), axis=1)
        assert inner.any()
        for u, v in uv_crop[inner]:
            assert crop_img[int(round(v)), int(round(u))].min() > 200


def test_import_from_video(tmp_path):
    cap, T_wo, T_wc, images = _capture(tmp_path, frames_as="video")
    seq = arkit.import_arkit(cap, every=2)  # in place, like the reference
    assert seq.path == cap and seq.names == ("0", "2")
    np.testing.assert_allclose(seq.T_cam_obj[1], _expected_pose(T_wo, T_wc[2]), rtol=0, atol=1e-9)
    full = cv2.imread(str(seq.full_image_paths[1]))
    assert full.shape == (H, W, 3) and np.abs(full.astype(int) - images[2]).mean() < 3  # lossy mp4v


def test_dropped_pose_reference_indexing(tmp_path):
    cap, T_wo, T_wc, _ = _capture(tmp_path, away=(1,))
    with pytest.warns(UserWarning, match="earlier video frames"):
        seq = arkit.import_arkit(cap, tmp_path / "ref", object_dir=tmp_path, frames=cap / "frames")
    # the reference: pose lines 0, 2, 3 go to video frames 0, 1, 2
    assert seq.names == ("0", "1", "2")
    np.testing.assert_allclose(seq.T_cam_obj[1], _expected_pose(T_wo, T_wc[2]), rtol=0, atol=1e-9)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fixed = arkit.import_arkit(cap, tmp_path / "fixed", object_dir=tmp_path, frames=cap / "frames",
                                   reference_pose_index=False)
    assert fixed.names == ("0", "2", "3")
    np.testing.assert_allclose(fixed.T_cam_obj[1], _expected_pose(T_wo, T_wc[2]), rtol=0, atol=1e-9)


def test_frames_txt_intrinsics_are_averaged(tmp_path):
    (tmp_path / "Frames.txt").write_text("# t, frame, fx, fy, cx, cy\n0.0, 0, 300, 310, 160, 120\n"
                                          "0.1, 1, 302, 312, 159, 119\n")
    np.testing.assert_allclose(arkit.read_capture_intrinsics(tmp_path),
                               [[301, 0, 159.5], [0, 311, 119.5], [0, 0, 1]], rtol=0, atol=1e-12)


def test_quaternion_matches_rodrigues():
    R, _ = cv2.Rodrigues(np.array([0.3, -1.1, 0.4]))
    q = _quat_wxyz(R)
    np.testing.assert_allclose(arkit.quat_wxyz_to_matrix(q), R, atol=1e-12)
    np.testing.assert_allclose(arkit.quat_wxyz_to_matrix(3.0 * q), R, atol=1e-12)  # normalised


def test_bad_files_are_named(tmp_path):
    cap, *_ = _capture(tmp_path)
    p = cap / "ARposes.txt"
    p.write_text(p.read_text() + "0.5, 1, 2, 3, 1, 0, 0\n")
    with pytest.raises(op.CaptureError, match=r"ARposes\.txt:6: expected 8 values, got 7"):
        arkit.import_arkit(cap, frames=cap / "frames")
    (cap / "Box.txt").write_text("header\n0,0,0,0.1,0.1,0.1,0,0,0,0\n")
    with pytest.raises(op.CaptureError, match=r"Box\.txt:2: quaternion"):
        arkit.read_box_txt(cap / "Box.txt")
    (cap / "intrinsics.txt").write_text("fx: 300\nfy: 300\ncx: 1\n")
    with pytest.raises(op.CaptureError, match=r"intrinsics\.txt: missing cy"):
        arkit.read_capture_intrinsics(cap)
    with pytest.raises(op.CaptureError, match="missing video"):
        list(arkit.iter_frames(cap / "Frames.m4v"))
