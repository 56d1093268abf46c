"""LINEMOD as converted by the reference: object reader (model, diameter, ADD-S rule, 3x4 poses) and converter."""

import cv2
import numpy as np
import pytest
import trimesh
from onepose_jax.data import linemod as lm
from onepose_jax.data import onepose as op

SIZE = np.array([0.08, 0.06, 0.1])


def _pose34(rng):
    R, _ = cv2.Rodrigues(rng.normal(size=3))
    return np.concatenate([R, [[0.01], [-0.02], [0.9]]], axis=1)


def _object(tmp_path, name="0810-lm10-others", model_scale=1.0):
    obj = tmp_path / name
    op.write_box(obj, lm.linemod_box_corners(SIZE))
    trimesh.creation.box(extents=SIZE * model_scale).export(obj / "model_eval.ply")
    np.savetxt(obj / "diameter.txt", np.array([np.linalg.norm(SIZE)]))
    rng = np.random.default_rng(0)
    for seq in ("lm10-1", "lm10-3"):
        for i in range(2):
            T = np.eye(4)
            T[:3] = _pose34(rng)
            op.write_frame(obj / seq, i, np.zeros((256, 256, 3), np.uint8), np.diag([800.0, 800.0, 1.0]), T,
                           image_full=np.zeros((48, 64, 3), np.uint8), K_full=lm.LINEMOD_K)
            np.savetxt(obj / seq / "poses_ba" / f"{i}.txt", T[:3])  # the reference copies 3x4 pose files
    return obj


def test_read_object(tmp_path):
    obj = lm.read_linemod_object(_object(tmp_path))
    assert obj.symmetric and obj.lm_id == 10
    assert obj.diameter == pytest.approx(np.linalg.norm(SIZE), abs=1e-15)
    np.testing.assert_allclose(obj.model_points.max(0) - obj.model_points.min(0), SIZE, atol=1e-12)
    assert [p.name for p in obj.sequence_dirs] == ["lm10-1", "lm10-3"]
    test = obj.sequence(-1)
    assert test.path.name == "lm10-3" and test.T_cam_obj.shape == (2, 4, 4)
    assert np.array_equal(test.T_cam_obj[:, 3], np.tile([0.0, 0.0, 0.0, 1.0], (2, 1)))
    np.testing.assert_array_equal(test.K_full[0], lm.LINEMOD_K)
    with pytest.raises(op.CaptureError, match="must be 4x4"):
        op.read_sequence(obj.sequence_dirs[0])  # 3x4 only where asked for


def test_non_symmetric_and_corner_order(tmp_path):
    obj = lm.read_linemod_object(_object(tmp_path, "0801-lm1-others"))
    assert not obj.symmetric and obj.lm_id == 1
    c = obj.box_corners
    assert c[1].tolist() == (SIZE / 2 * [-1, -1, 1]).tolist() and c[7].tolist() == (SIZE / 2 * [1, 1, -1]).tolist()


def test_model_in_millimetres_is_caught(tmp_path):
    obj = _object(tmp_path, model_scale=1000.0)
    with pytest.raises(op.CaptureError, match=r"model_eval\.ply: model extents .* \(units differ"):
        lm.read_linemod_object(obj)
    assert lm.read_linemod_object(obj, check_units=False).model_points.max() > 10


def test_missing_files_named(tmp_path):
    obj = _object(tmp_path)
    (obj / "diameter.txt").write_text("-1\n")
    with pytest.raises(op.CaptureError, match=r"diameter\.txt: diameter must be one positive number"):
        lm.read_linemod_object(obj)
    (obj / "model_eval.ply").unlink()
    with pytest.raises(op.CaptureError, match=r"model_eval\.ply: missing model file"):
        lm.read_linemod_object(obj)


def _cdpn(tmp_path, boxes):
    src = tmp_path / "real_test" / "cat"
    src.mkdir(parents=True)
    rng = np.random.default_rng(1)
    for dataset_id, box in boxes.items():
        cv2.imwrite(str(src / f"{dataset_id}-color.png"), rng.integers(0, 255, (480, 640, 3), dtype=np.uint8))
        np.savetxt(src / f"{dataset_id}-pose.txt", _pose34(rng))
        np.savetxt(src / f"{dataset_id}-box.txt", np.array(box))
    return src


def test_convert_gt_boxes(tmp_path):
    src = _cdpn(tmp_path, {"000010": [300.7, 200.2, 101.9, 60.0], "000002": [10.0, 20.0, 50.0, 80.0]})
    seq = lm.convert_linemod_sequence(src, tmp_path / "out" / "lm6-2")
    assert seq.names == ("0", "1")
    assert (tmp_path / "out" / "lm6-2" / "source_names.txt").read_text() == "0 000002\n1 000010\n"
    np.testing.assert_array_equal(seq.T_cam_obj[1][:3], np.loadtxt(src / "000010-pose.txt"))
    # box 300,200,101,60 -> +int(30.3)=30 / +int(18.0)=18 per side: x 270..431 (side 161), y 182..278
    s = 256 / 161
    fx, fy, cx, cy = lm.LINEMOD_K[0, 0], lm.LINEMOD_K[1, 1], lm.LINEMOD_K[0, 2], lm.LINEMOD_K[1, 2]
    expected = np.array([[s * fx, 0, s * (cx - 350.5) + 128], [0, s * fy, s * (cy - 230.0) + 128], [0, 0, 1]])
    np.testing.assert_allclose(seq.K_crop[1], expected, rtol=0, atol=1e-9)
    crop = cv2.imread(str(seq.image_paths[1]))
    assert crop.shape == (256, 256, 3)
    np.testing.assert_array_equal(cv2.imread(str(seq.full_image_paths[1])), cv2.imread(str(src / "000010-color.png")))


def test_convert_yolo_boxes_pick_lowest_column_5(tmp_path):
    src = _cdpn(tmp_path, {"000001": [0, 0, 10, 10]})
    labels = tmp_path / "labels"
    labels.mkdir()
    np.savetxt(labels / "000001.txt", np.array([[0, 0.5, 0.5, 0.2, 0.2, 0.9], [0, 0.25, 0.5, 0.125, 0.25, 0.1]]))
    assert lm.yolo_box_xywh(labels / "000001.txt", (480, 640)).tolist() == [120, 180, 80, 120]
    seq = lm.convert_linemod_sequence(src, tmp_path / "out" / "lm6-3", yolo_labels=labels)
    # box 120,180,80,120 grown by 24/36 per side: x 96..224 (side 128) -> scale 2
    assert seq.K_crop[0][0, 0] == pytest.approx(2 * lm.LINEMOD_K[0, 0], rel=1e-12)


def test_convert_errors_named(tmp_path):
    src = _cdpn(tmp_path, {"000001": [0, 0, 10]})
    with pytest.raises(op.CaptureError, match=r"000001-box\.txt: box must be 4 numbers"):
        lm.convert_linemod_sequence(src, tmp_path / "out")
    (src / "000001-pose.txt").unlink()
    with pytest.raises(op.CaptureError, match=r"000001-pose\.txt: missing pose file"):
        lm.convert_linemod_sequence(src, tmp_path / "out")
