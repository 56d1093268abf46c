"""OnePose layout: exact round trips, natural sort, and each validation error naming its file."""

import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from onepose_jax.data import onepose as op
from onepose_jax.data.arkit import box_corners_from_extents, write_intrinsics_txt


def _pose(rng):
    R, _ = cv2.Rodrigues(rng.normal(size=3))
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = rng.normal(size=3) * 0.1 + [0, 0, 0.7]
    return T


def _K(rng):
    return np.array([[500 + rng.uniform(), 0.1, 250 + rng.uniform()], [0, 501 + rng.uniform(), 249.5], [0, 0, 1]])


def _write_seq(seq, rng, indices=(0, 1, 2), **kw):
    frames = {}
    for i in indices:
        f = dict(image_crop=rng.integers(0, 255, (16, 16, 3), dtype=np.uint8), K_crop=_K(rng), T_cam_obj=_pose(rng))
        f.update({k: v(rng) if callable(v) else v for k, v in kw.items()})
        op.write_frame(seq, i, **f)
        frames[str(i)] = f
    return frames


def test_natural_sort():
    names = ["10.png", "2.png", "1.png", "obj-10", "obj-2", "a1b10", "a1b9", "01.png"]
    assert op.natural_sorted(names) == ["01.png", "1.png", "2.png", "10.png", "a1b9", "a1b10", "obj-2", "obj-10"]


def test_frame_round_trip_exact(tmp_path):
    rng = np.random.default_rng(0)
    seq = tmp_path / "obj-1"
    frames = _write_seq(
        seq, rng, indices=(10, 2, 0, 1),
        image_full=lambda r: r.integers(0, 255, (20, 30, 3), dtype=np.uint8),
        K_full=_K, reproj_box=lambda r: r.normal(size=(8, 2)) * 100,
        extras=lambda r: {"depth": r.integers(0, 65535, (16, 16), dtype=np.uint16),
                          "mask": r.uniform(size=(16, 16)) > 0.5,
                          "normals": r.normal(size=(16, 16, 3)).astype(np.float32)},
    )
    s = op.read_sequence(seq, extras=("depth", "mask", "normals"), decode_images=True)
    assert s.names == ("0", "1", "2", "10") and len(s) == 4
    for j, n in enumerate(s.names):
        f = frames[n]
        assert np.array_equal(cv2.imread(str(s.image_paths[j]), cv2.IMREAD_UNCHANGED), f["image_crop"])
        assert np.array_equal(cv2.imread(str(s.full_image_paths[j]), cv2.IMREAD_UNCHANGED), f["image_full"])
        assert np.array_equal(s.K_crop[j], f["K_crop"]) and np.array_equal(s.T_cam_obj[j], f["T_cam_obj"])
        assert np.array_equal(s.K_full[j], f["K_full"]) and np.array_equal(s.reproj_box[j], f["reproj_box"])
        assert np.array_equal(op.read_extra(s.extra_paths["depth"][j]), f["extras"]["depth"])
        assert np.array_equal(op.read_extra(s.extra_paths["mask"][j]) > 0, f["extras"]["mask"])
        normals = op.read_extra(s.extra_paths["normals"][j])
        assert normals.dtype == np.float32 and np.array_equal(normals, f["extras"]["normals"])
    assert not [p for p in seq.rglob("*") if p.name.endswith(".tmp")]  # no temporary files left


def test_object_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    corners = box_corners_from_extents([0.1, 0.2, 0.3])
    op.write_box(tmp_path, corners)
    for name in ("cup-10", "cup-2", "cup-1"):
        _write_seq(tmp_path / name, rng, indices=(0,))
    (tmp_path / "notes").mkdir()  # not a sequence: no color/
    obj = op.read_object(tmp_path)
    assert np.array_equal(obj.box_corners, corners)
    assert [p.name for p in obj.sequence_dirs] == ["cup-1", "cup-2", "cup-10"]
    assert obj.sequence(-1).path.name == "cup-10"


def test_box_corner_order_is_reference_get_bbox3d():
    c = box_corners_from_extents([2.0, 4.0, 6.0])
    assert c[0].tolist() == [-1, -2, -3] and c[1].tolist() == [1, -2, -3] and c[2].tolist() == [1, -2, 3]
    assert c[3].tolist() == [-1, -2, 3] and np.array_equal(c[4:], c[:4] * [1, -1, 1])


def test_intrinsics_txt_round_trip_and_fallback(tmp_path):
    rng = np.random.default_rng(2)
    K = np.array([[1450.123456789, 0, 719.5], [0, 1451.5, 959.25], [0, 0, 1]])
    _write_seq(tmp_path, rng, indices=(0, 1))
    write_intrinsics_txt(tmp_path, K)
    assert np.array_equal(op.read_intrinsics_txt(tmp_path / "intrinsics.txt"), K)
    # intrin/ as the reference's symlink to intrin_ba/ is not full-image K: fall back to intrinsics.txt
    os.symlink("intrin_ba", tmp_path / "intrin")
    s = op.read_sequence(tmp_path)
    assert s.K_full.shape == (2, 3, 3) and np.array_equal(s.K_full[1], K)
    # the same when the symlink was materialised as a copy
    os.unlink(tmp_path / "intrin")
    shutil.copytree(tmp_path / "intrin_ba", tmp_path / "intrin")
    assert np.array_equal(op.read_sequence(tmp_path).K_full[0], K)
    (tmp_path / "intrinsics.txt").unlink()
    assert op.read_sequence(tmp_path).K_full is None


def _expect(seq, match_file, match_msg, **kw):
    with pytest.raises(op.CaptureError) as e:
        op.read_sequence(seq, **kw)
    msg = str(e.value)
    assert str(match_file) in msg and match_msg in msg, msg
    return msg


@pytest.fixture
def seq(tmp_path):
    _write_seq(tmp_path / "s", np.random.default_rng(3), indices=(0, 1, 2))
    return tmp_path / "s"


def test_corrupt_image_named(seq):
    (seq / "color" / "1.png").write_bytes(b"not an image at all....")
    _expect(seq, seq / "color" / "1.png", "bad header")


def test_truncated_png_needs_decode(seq):
    p = seq / "color" / "2.png"
    p.write_bytes(p.read_bytes()[:40])
    op.read_sequence(seq)  # header check passes
    _expect(seq, p, "cannot be decoded", decode_images=True)


def test_missing_and_extra_frames_named(seq):
    (seq / "poses_ba" / "1.txt").unlink()
    msg = _expect(seq, seq / "poses_ba", "missing frames ['1']")
    assert "extra frames" not in msg
    np.savetxt(seq / "poses_ba" / "1.txt", np.eye(4))
    np.savetxt(seq / "intrin_ba" / "7.txt", np.eye(3))
    _expect(seq, seq / "intrin_ba", "extra frames ['7']")


def test_optional_folder_missing_frame(seq):
    (seq / "reproj_box").mkdir()
    np.savetxt(seq / "reproj_box" / "0.txt", np.zeros((8, 2)))
    _expect(seq, seq / "reproj_box", "missing frames ['1', '2']")
    with pytest.warns(UserWarning, match=r"missing frames \['1', '2'\]; ignoring reproj_box/"):
        assert op.read_sequence(seq, strict_optional=False).reproj_box is None


def test_intrinsics_errors_named(seq):
    p = seq / "intrin_ba" / "0.txt"
    np.savetxt(p, np.eye(4))
    _expect(seq, p, "must be 3x3")
    np.savetxt(p, np.diag([500.0, -1.0, 1.0]))
    _expect(seq, p, "non-positive focal length")
    p.write_text("1 2 x\n")
    _expect(seq, p, "cannot read intrinsics")


@pytest.mark.parametrize(
    "T, msg",
    [
        (np.diag([1.0, 1.0, 1.0]), "must be 4x4"),
        (np.diag([1.1, 1.0, 1.0, 1.0]), "not orthonormal"),
        (np.diag([1.0, 1.0, -1.0, 1.0]), "determinant"),
        (np.vstack([np.eye(4)[:3], [0.0, 0.0, 0.1, 1.0]]), "last row"),
    ],
)
def test_pose_errors_named(seq, T, msg):
    p = seq / "poses_ba" / "2.txt"
    np.savetxt(p, T)
    _expect(seq, p, msg)


def test_empty_and_missing(tmp_path):
    (tmp_path / "color").mkdir()
    _expect(tmp_path, tmp_path / "color", "empty sequence")
    with pytest.raises(op.CaptureError, match="missing image folder"):
        op.read_sequence(tmp_path / "nope")


def test_box_errors_named(tmp_path):
    p = tmp_path / "box3d_corners.txt"
    with pytest.raises(op.CaptureError, match="missing box corners"):
        op.read_object(tmp_path)
    np.savetxt(p, np.zeros((4, 3)))
    with pytest.raises(op.CaptureError) as e:
        op.read_object(tmp_path)
    assert str(p) in str(e.value) and "8x3" in str(e.value)
    with pytest.raises(op.CaptureError, match="8x3"):
        op.write_box(tmp_path, np.zeros((8, 2)))


def test_writer_validates_before_writing(tmp_path):
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(op.CaptureError, match="T_cam_obj"):
        op.write_frame(tmp_path, 0, np.zeros((8, 8), np.uint8), np.eye(3), bad)
    with pytest.raises(ValueError, match="uint8 or uint16"):
        op.write_frame(tmp_path, 0, np.zeros((8, 8), np.float32), np.eye(3), np.eye(4))
    with pytest.raises(ValueError, match="reserved"):
        op.write_frame(tmp_path, 0, np.zeros((8, 8), np.uint8), np.eye(3), np.eye(4), extras={"color": bad})
    with pytest.raises(ValueError, match=r"extras\['mask'\] must be \[H, W\]"):
        op.write_frame(tmp_path, 0, np.zeros((8, 8), np.uint8), np.eye(3), np.eye(4),
                       extras={"depth": np.zeros((8, 8), np.uint16), "mask": np.zeros((8, 8, 5), np.uint8)})
    with pytest.raises(ValueError, match="plain file stem"):
        op.write_frame(tmp_path, "../x", np.zeros((8, 8), np.uint8), np.eye(3), np.eye(4))
    assert list(Path(tmp_path).rglob("*.*")) == []
